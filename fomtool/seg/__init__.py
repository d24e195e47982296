"""The segmenter: SAM3 through transformers with injectable prompt tokens."""
