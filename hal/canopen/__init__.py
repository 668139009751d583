"""CiA 402 drives over CANopen: the PDO layout shared with the simulator, the master."""
