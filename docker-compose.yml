# Generated from shared/service_table.py by `make compose`; a test checks it. Do not edit by hand.
name: ptp
services:
  zenoh-router:
    image: eclipse/zenoh:1.10.2
    command:
    - --listen
    - tcp/0.0.0.0:7447
    - --no-multicast-scouting
    ports:
    - 127.0.0.1:7447:7447
    restart: unless-stopped
  simulator:
    build:
      context: .
      dockerfile: Dockerfile
    image: ptp-simulator:latest
    command:
    - python
    - -m
    - services.simulator
    environment:
      PTP_ZENOH_MODE: client
      PTP_ZENOH_CONNECT: tcp/zenoh-router:7447
      PTP_LOG_FORMAT: json
    depends_on:
    - zenoh-router
    restart: unless-stopped
    healthcheck:
      test:
      - CMD
      - python
      - -m
      - shared.healthcheck
      - simulator
      interval: 10s
      timeout: 10s
      retries: 3
      start_period: 30s
  decoder:
    build:
      context: .
      dockerfile: Dockerfile
    image: ptp-decoder:latest
    command:
    - python
    - -m
    - services.decoder
    environment:
      PTP_ZENOH_MODE: client
      PTP_ZENOH_CONNECT: tcp/zenoh-router:7447
      PTP_LOG_FORMAT: json
    depends_on:
    - zenoh-router
    restart: unless-stopped
    healthcheck:
      test:
      - CMD
      - python
      - -m
      - shared.healthcheck
      - decoder
      interval: 10s
      timeout: 10s
      retries: 3
      start_period: 30s
  inference:
    build:
      context: .
      dockerfile: Dockerfile
    image: ptp-inference:latest
    command:
    - python
    - -m
    - services.inference
    environment:
      PTP_ZENOH_MODE: client
      PTP_ZENOH_CONNECT: tcp/zenoh-router:7447
      PTP_LOG_FORMAT: json
    depends_on:
    - zenoh-router
    restart: unless-stopped
    healthcheck:
      test:
      - CMD
      - python
      - -m
      - shared.healthcheck
      - inference
      interval: 10s
      timeout: 10s
      retries: 3
      start_period: 30s
  self_supervision:
    build:
      context: .
      dockerfile: Dockerfile
    image: ptp-self_supervision:latest
    command:
    - python
    - -m
    - services.self_supervision
    environment:
      PTP_ZENOH_MODE: client
      PTP_ZENOH_CONNECT: tcp/zenoh-router:7447
      PTP_LOG_FORMAT: json
    depends_on:
    - zenoh-router
    restart: unless-stopped
    healthcheck:
      test:
      - CMD
      - python
      - -m
      - shared.healthcheck
      - self_supervision
      interval: 10s
      timeout: 10s
      retries: 3
      start_period: 30s
    volumes:
    - ptp-self_supervision:/app/var/self_supervision
  trainer:
    build:
      context: .
      dockerfile: Dockerfile
    image: ptp-trainer:latest
    command:
    - python
    - -m
    - services.trainer
    environment:
      PTP_ZENOH_MODE: client
      PTP_ZENOH_CONNECT: tcp/zenoh-router:7447
      PTP_LOG_FORMAT: json
    depends_on:
    - zenoh-router
    restart: unless-stopped
    healthcheck:
      test:
      - CMD
      - python
      - -m
      - shared.healthcheck
      - trainer
      interval: 10s
      timeout: 10s
      retries: 3
      start_period: 30s
    volumes:
    - ptp-trainer:/app/var/trainer
volumes:
  ptp-self_supervision: {}
  ptp-trainer: {}
