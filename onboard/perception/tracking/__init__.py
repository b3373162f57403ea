"""Single-object tracking: the boxes, the OTB evaluation, OpenCV's trackers and the project's
Reptile meta-tracker (docs/tracking.md)."""
