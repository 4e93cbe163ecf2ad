"""`semmap demo`: the most complete end-to-end run the project can do today."""
