"""Data stages: capture, cutout, compose, and the image and COCO formats they share."""
