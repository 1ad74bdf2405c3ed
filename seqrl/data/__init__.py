"""The one data pipeline: episodes -> targets -> windows -> batches."""
