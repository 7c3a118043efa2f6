"""Hardware-in-the-loop: the robot's stand-in (plant, motor-driver emulators, buses)."""
