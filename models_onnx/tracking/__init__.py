"""The tracker's models: the frozen feature graph (NanoTrack's backbone + RoIAlign) and the
Reptile meta-training of its head (docs/tracking.md)."""
