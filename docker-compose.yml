# Saroa trajectory service: a zenoh router, the service, and the simulated arm on a vcan
# interface of the host. CAN interfaces live in the host's network namespace, so every
# container uses host networking (the router listens on 127.0.0.1:7447 of the host).
#
# Host set-up (once per boot):
#   sudo modprobe vcan
#   sudo ip link add dev vcan0 type vcan
#   sudo ip link set up vcan0
# Then: docker compose up --build. Clients connect to tcp/127.0.0.1:7447 (the router).
# Recordings land in ./recordings; view one with `saroa replay recordings/<file>.rrd`.
version: "3.8"

services:
  zenoh:
    image: eclipse/zenoh:1.1.0
    network_mode: host
    restart: unless-stopped
    command: ["-l", "tcp/127.0.0.1:7447", "--no-multicast-scouting"]

  sim-arm:
    build: .
    image: saroa-trajectory:latest
    network_mode: host
    restart: unless-stopped
    command: ["sim-arm", "--interface", "socketcan", "--channel", "vcan0"]

  saroa:
    build: .
    image: saroa-trajectory:latest
    network_mode: host
    restart: unless-stopped
    depends_on:
      - zenoh
      - sim-arm
    volumes:
      - ./config/compose.toml:/etc/saroa/saroa.toml:ro
      - ./recordings:/data/recordings
      - ./journal:/data/journal
    command: ["serve", "--config", "/etc/saroa/saroa.toml"]
    stop_signal: SIGTERM
    stop_grace_period: 20s
