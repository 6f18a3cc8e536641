"""The simulated patient, robot, EM tracker and camera (the embedded default)."""
