"""tokensteer-kinematics."""
