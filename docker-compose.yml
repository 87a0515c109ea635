# PostgreSQL + twin-server + rt-controller, configured from environment variables only.
# Docker cannot run on the project's development machines: tests/test_docker_compose.py checks
# this file against the settings classes, and tests/test_wheel.py runs the image's commands
# from the same wheel outside the checkout.
#   TWIN_API_TOKEN=$(openssl rand -hex 24) docker compose up --build
# The published ports are bound to the host's loopback; to open the dashboard to the shop
# network, publish 8000 on an interface (the API token is then what guards it). The ADS port
# is not published at all: only the twin talks to the controller, over the compose network.
# Two replicas and four controllers on one PostgreSQL: docker-compose.fleet.yml (docs/fleet.md).
services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: contour_twin
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-contour_twin}
      POSTGRES_DB: contour_twin
    volumes:
      - pgdata:/var/lib/postgresql/data
    networks: [twin]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U contour_twin -d contour_twin"]
      interval: 2s
      retries: 30

  rt-controller:
    build: .
    command: ["rt-controller"]
    environment:
      RT_MACHINE_FILE: well_damped_ac_head      # a shipped machine, by name
      RT_PLANT_FILE: mismatch                   # a shipped plant, by name
      RT_BIND_HOST: 0.0.0.0
      RT_TCP_PORT: "48898"
      RT_AMS_NET_ID: 10.77.0.2.1.1
      RT_ALLOWED_HOSTS: '["10.77.0.3"]'          # only the twin-server container may connect
      RT_SCHED_PRIORITY: "80"                   # SCHED_FIFO, permitted by the rtprio ulimit below
    ulimits:
      rtprio: 90                                # lets the non-root loop process use SCHED_FIFO <= 90
      memlock: -1
    networks:
      twin:
        ipv4_address: 10.77.0.2
    healthcheck:
      # The ADS port accepts connections (the process prints its ready line only after that).
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 48898), 2).close()"]
      interval: 5s
      timeout: 3s
      retries: 12

  twin-server:
    build: .
    command: ["twin-server", "--migrate"]  # PostgreSQL: apply the schema migrations at start-up
    depends_on:
      postgres:
        condition: service_healthy
      rt-controller:
        condition: service_healthy
    environment:
      TWIN_HOST: 0.0.0.0
      TWIN_PORT: "8000"
      TWIN_DATABASE_URL: postgresql+psycopg://contour_twin:${POSTGRES_PASSWORD:-contour_twin}@postgres:5432/contour_twin
      TWIN_API_TOKEN: "${TWIN_API_TOKEN:?set TWIN_API_TOKEN, the server binds beyond loopback}"
      TWIN_MACHINES: '[{"id": "m1", "ams_net_id": "10.77.0.2.1.1", "host": "10.77.0.2", "tcp_port": 48898}]'
    networks:
      twin:
        ipv4_address: 10.77.0.3
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health', timeout=2)"]
      interval: 5s
      timeout: 3s
      retries: 12

networks:
  twin:
    ipam:
      config:
        - subnet: 10.77.0.0/24

volumes:
  pgdata:
