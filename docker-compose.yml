# Saroa trajectory service: a zenoh router, the service, and the simulated arm on a CAN
# interface of the host. CAN interfaces live in the host's network namespace, so every
# container uses host networking.
#
# 1. Certificates and access rules (once): the router enforces them for every client.
#      saroa security init ./security --router tls/localhost:7447
#    For a console on another machine, name the router as that machine reaches it (it then
#    listens on every address, tls/0.0.0.0:7447; open TCP 7447 to the console only):
#      saroa security init ./security --router tls/saroa-or1.hospital.lan:7447
#    and give the console security/operator.json5 (or observer.json5) with its key pair:
#      saroa client state --zenoh-config operator.json5
# 2. The CAN interface (once per boot). The simulated arm on a virtual bus:
#      sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0
#    A real arm on can0 (the bitrate must equal [bus] bitrate in config/compose.toml):
#      sudo ip link set can0 type can bitrate 1000000 restart-ms 100
#      sudo ip link set up can0
#    then set channel = "can0" in config/compose.toml and drop the sim-arm service.
# 3. docker compose up --build. Journal and recordings land in ./data.
#    View a recording with: saroa replay data/recordings/<file>.rrd
#
# The router image and the Python package run the same zenoh (1.10.2, pinned in pyproject.toml).

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    network_mode: host
    restart: unless-stopped
    volumes:
      - ./security:/etc/saroa/security:ro
    working_dir: /etc/saroa/security  # router.json5's paths are relative to its folder
    command: ["-c", "/etc/saroa/security/router.json5", "--no-multicast-scouting"]

  sim-arm:
    build: .
    image: saroa-trajectory:latest
    network_mode: host
    restart: unless-stopped
    command: ["sim-arm", "--interface", "socketcan", "--channel", "vcan0"]
    healthcheck:  # the bus the service needs is up
      test: ["CMD", "python", "-c", "import pathlib, sys; f = pathlib.Path('/sys/class/net/vcan0/flags'); sys.exit(0 if f.exists() and int(f.read_text(), 16) & 1 else 1)"]
      interval: 5s
      timeout: 3s
      retries: 3

  saroa:
    build: .
    image: saroa-trajectory:latest
    network_mode: host
    restart: unless-stopped
    depends_on:
      zenoh:
        condition: service_started
      sim-arm:
        condition: service_healthy
    volumes:
      - ./config/compose.toml:/etc/saroa/saroa.toml:ro
      - ./security:/etc/saroa/security:ro
      - ./data:/data
    command:
      ["serve", "--config", "/etc/saroa/saroa.toml", "--config", "/etc/saroa/security/serve.toml"]
    healthcheck:  # answered through the router, with the observer's certificate
      test: ["CMD", "saroa", "client", "state", "--zenoh-config", "/etc/saroa/security/observer.json5"]
      interval: 10s
      timeout: 8s
      start_period: 60s
      retries: 3
    stop_signal: SIGTERM
    # saroa serve exits within 2 s of SIGTERM in every phase (service/serve_main.py,
    # tests/test_cli.py); 10 s leaves room for a slow host
    stop_grace_period: 10s
