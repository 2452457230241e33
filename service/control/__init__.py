"""The control process: the CAN bus, the SYNC cycle, the streaming loop and the safety shell,
in a process of their own at real-time priority (``service.control.interface``)."""
