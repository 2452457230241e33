"""CAN driver abstraction for the Saroa arm: CANopen CiA 402 cyclic synchronous position over
python-can, and the simulated arm."""
