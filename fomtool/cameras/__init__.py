"""Cameras: one interface (`Camera`) for OpenCV devices, video files, image folders and the
simulator."""

from fomtool.cameras.base import Camera, Frame
from fomtool.cameras.open import open_camera

__all__ = ["Camera", "Frame", "open_camera"]
