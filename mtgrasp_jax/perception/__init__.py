"""Perception, the paper's first part: region proposals, object detection and grasp
detection on the shared C4 features (each head with its targets, loss and decoding)."""
