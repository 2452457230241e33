"""Hardware-in-loop tests: real SocketCAN vcan0 (user-mode Linux, or the host kernel)."""
