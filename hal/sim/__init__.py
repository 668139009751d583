"""The loopback simulator: CiA 402 drives on the wire over the robot's physics."""
