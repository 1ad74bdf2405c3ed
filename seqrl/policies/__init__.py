"""Rollout policies, one module per head, and the behaviour policies of `seqrl collect`, over `base.Policy`."""
