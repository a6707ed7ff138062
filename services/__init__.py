"""DREAM: a workspace video and one instruction in, a LeRobot dataset out."""
