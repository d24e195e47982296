"""Cameras: one interface (`Camera`) for OpenCV devices, video files, image folders and the simulator."""
