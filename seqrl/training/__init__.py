"""The one trainer (`trainer.fit`), its checkpoints and its optimizer schedule."""
