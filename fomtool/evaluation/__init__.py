"""eval-seg: FO segmentation metrics and the evaluation runner."""
