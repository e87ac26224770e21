# A two-node lab: plant and controller share no network, they reach each other only
# through netem. Works with `docker compose` (v2) and Debian's `docker-compose` 1.29.
#
#   HIL_TRANSPORT=tcp HIL_DURATION=20 docker-compose up --build     # ends by itself
#   HIL_DURATION=0 docker-compose up -d; ...; docker-compose down  # runs until stopped
#
# Recordings: ./recordings/$HIL_SESSION/{plant,netem,controller}.mcap, HIL_SESSION by default
# compose-YYYYmmdd-HHMMSS (UTC; keygen prints it), a new one per `up` (finished files also
# after `docker-compose down`: SIGTERM makes every node close its recording).
# The controller runs HIL_DURATION s; the plant and netem, started before it, linger 30 and
# 15 s longer (--linger), so the session ends by itself with the plant the last to stop.
#
# Real time (README, "Docker compose"): the plant's tick gets a CPU of its own (the plant's
# cpuset holds two CPUs and the plant takes the higher for its tick, its recorder and link
# processes the other; netem and the controller share that other one: HIL_PLANT_CPUSET and
# HIL_NODES_CPUSET move them), SCHED_FIFO (CAP_SYS_NICE and a real-time budget the engine
# must have: dockerd --cpu-rt-runtime=950000) and the zero wake-up latency request
# (/dev/cpu_dma_latency). Without them the plant runs under SCHED_OTHER and says so in the log.
x-node: &node
  image: hydraulic-hil:latest    # built once, by keygen (the first service to start)
  # Each node runs in the session's folder, /recordings/NAME, NAME from keygen (below). With
  # HIL_ZENOH_ROUTER (e.g. tcp/router:7447, the router profile) every node is a zenoh client of
  # that router and nothing else: it waits until the router answers, then runs with
  # `--zenoh-mode client --connect $$HIL_ZENOH_ROUTER --listen=` after its own flags.
  entrypoint: [sh, -c, 'd="/recordings/$$(cat /keys/session.name)" && mkdir -p "$$d" && cd "$$d" && if [ -n "$$HIL_ZENOH_ROUTER" ]; then set -- "$$@" --zenoh-mode client --connect "$$HIL_ZENOH_ROUTER" --listen=; a="$${HIL_ZENOH_ROUTER#tcp/}"; until python -c "import socket, sys; socket.create_connection((sys.argv[1], int(sys.argv[2])), 1)" "$${a%:*}" "$${a##*:}" 2>/dev/null; do sleep 0.2; done; fi; exec hil "$$@"', hil]
  environment:
    HIL_TRANSPORT: ${HIL_TRANSPORT:-zenoh}
    HIL_DURATION: ${HIL_DURATION:-30}
    HIL_DELAY: ${HIL_DELAY:-}  # empty: the session default, the paper's RTT
    HIL_SEED: ${HIL_SEED:-0}
    HIL_SCENARIO: ${HIL_SCENARIO:-}
    HIL_ZENOH_ROUTER: ${HIL_ZENOH_ROUTER:-}
  volumes:
    - ${HIL_RECORDINGS:-./recordings}:/recordings
    - keys:/keys:ro
  stop_grace_period: 15s

services:
  # The session key (docs/protocol.md, Authentication): $HIL_KEY if given, else a fresh random
  # one, into a volume that the plant, netem (it drops forged frames) and the controller mount.
  keygen:
    image: hydraulic-hil:latest
    build: .
    # and the session's name: $HIL_SESSION, else a fresh dated one (as `hil lab` does), so that
    # one session never overwrites another's recordings
    entrypoint: [python, -c, "import os, secrets, time; k = os.environ.get('HIL_KEY') or secrets.token_hex(32); f = os.open('/keys/session.key', os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600); os.write(f, k.encode()); os.close(f); n = os.environ.get('HIL_SESSION') or time.strftime('compose-%Y%m%d-%H%M%S', time.gmtime()); open('/keys/session.name', 'w').write(n); print('session', n)"]
    environment:
      HIL_KEY: ${HIL_KEY:-}
      HIL_SESSION: ${HIL_SESSION:-}
    volumes: [keys:/keys]
    network_mode: none

  plant:
    <<: *node
    command: [plant, --listen, "tcp/0.0.0.0:7400", --prefix, hil/plant,
              --record, plant.mcap,
              --health-file, /tmp/health, --linger, "30"]
    networks: [plantnet]
    environment: &keyed
      HIL_TRANSPORT: ${HIL_TRANSPORT:-zenoh}
      HIL_DURATION: ${HIL_DURATION:-30}
      HIL_DELAY: ${HIL_DELAY:-}  # empty: the session default, the paper's RTT
      HIL_SEED: ${HIL_SEED:-0}
      HIL_SCENARIO: ${HIL_SCENARIO:-}
      HIL_ZENOH_ROUTER: ${HIL_ZENOH_ROUTER:-}
      HIL_KEY_FILE: /keys/session.key
    volumes:
      - ${HIL_RECORDINGS:-./recordings}:/recordings
      - keys:/keys:ro
    depends_on:
      keygen:
        condition: service_completed_successfully
    cap_add: [SYS_NICE]          # SCHED_FIFO for the 2 kHz loop (logged fallback without),
    cpu_rt_runtime: 400000       # drawn on the engine's real-time budget (cgroup v1 RT groups)
    cpuset: "${HIL_PLANT_CPUSET:-0-1}"
    devices: [/dev/cpu_dma_latency]
    healthcheck:
      test: [CMD, python, -c, "import os,sys,time; sys.exit(time.time() - os.path.getmtime('/tmp/health') > 3)"]
      interval: 1s
      timeout: 3s
      retries: 30
      start_period: 60s

  netem:
    <<: *node
    command: [netem, --listen, "tcp/0.0.0.0:7401", --connect, "tcp/plant:7400", --rt-priority, "0",
              --plant-prefix, hil/plant, --controller-prefix, hil/controller,
              --record, netem.mcap,
              --health-file, /tmp/health, --linger, "15"]
    networks: [plantnet, ctrlnet]
    environment: *keyed
    volumes:
      - ${HIL_RECORDINGS:-./recordings}:/recordings
      - keys:/keys:ro
    # No SCHED_FIFO for netem here: a container's real-time budget is a hard cap per second,
    # and netem's threads (zenoh's among them) under FIFO spent it, so it stalled for the rest
    # of each second (the plant's samples reached it 255 ms late at the median).
    cpuset: "${HIL_NODES_CPUSET:-0}"
    depends_on:
      plant:
        condition: service_healthy
    healthcheck:
      test: [CMD, python, -c, "import os,sys,time; sys.exit(time.time() - os.path.getmtime('/tmp/health') > 3)"]
      interval: 1s
      timeout: 3s
      retries: 30
      start_period: 60s

  controller:
    <<: *node
    command: [controller, --connect, "tcp/netem:7401", --prefix, hil/controller,
              --record, controller.mcap,
              --health-file, /tmp/health]
    networks: [ctrlnet]
    environment: *keyed
    volumes:
      - ${HIL_RECORDINGS:-./recordings}:/recordings
      - keys:/keys:ro
    cpuset: "${HIL_NODES_CPUSET:-0}"
    # Started with netem, not after it is healthy: it connects when netem listens (it retries),
    # and a loaded host's serial start-up could outlast the plant's duration + linger.
    depends_on:
      netem:
        condition: service_started
    healthcheck:
      test: [CMD, python, -c, "import os,sys,time; sys.exit(time.time() - os.path.getmtime('/tmp/health') > 3)"]
      interval: 1s
      timeout: 3s
      retries: 30
      start_period: 60s

  # Optional, zenoh only: `docker-compose --profile router --profile recorder up`. Alone, the
  # router joins the peers (it connects to the plant and to netem's controller side). With
  # HIL_ZENOH_ROUTER=tcp/router:7447 every node is its client instead (the router connects to
  # nobody), and the bus recorder, a client too, sees the commands as well as the states:
  #   HIL_ZENOH_ROUTER=tcp/router:7447 docker-compose --profile router up --build
  router:
    <<: *node
    profiles: [router]
    # no session folder (it records nothing); in client mode the nodes connect to it
    entrypoint: [sh, -c, 'exec hil "$$@" $${HIL_ZENOH_ROUTER:+--connect=}', hil]
    command: [zenoh-router, --listen, "tcp/0.0.0.0:7447",
              --connect, "tcp/plant:7400,tcp/netem:7401", --linger, "45"]
    networks: [plantnet, ctrlnet]
    # started with the nodes (it retries the peers it joins; client nodes wait for it), and
    # lingering past the plant (30 s), the last of its clients
    depends_on:
      keygen:
        condition: service_completed_successfully

  bus-recorder:
    <<: *node
    profiles: [recorder]
    command: [record-bus, --transport, zenoh, --prefix, hil,
              --connect, "tcp/plant:7400,tcp/netem:7401", --linger, "15",
              --record, bus.mcap]
    networks: [plantnet, ctrlnet]
    depends_on: [plant, netem]

networks:
  plantnet: {}
  ctrlnet: {}

volumes:
  keys: {}
