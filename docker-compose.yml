# docker compose up -d   (set WOSPLAN_TOKEN in the environment or an .env file first)
services:
  wosplan:
    build: .
    image: wosplan:latest
    ports:
      - "8080:8080"
    environment:
      WOSPLAN_TOKEN: ${WOSPLAN_TOKEN:?set WOSPLAN_TOKEN to the API token clients will send}
      WOSPLAN_LOG_LEVEL: ${WOSPLAN_LOG_LEVEL:-info}
    volumes:
      # robot and cell configs, editable on the host without rebuilding the image
      - ./configs:/etc/wosplan/configs:ro
    command: ["wosplan", "serve", "--host", "0.0.0.0", "--port", "8080", "--cell", "/etc/wosplan/configs/cells/default.toml"]
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8080/healthz', timeout=2).status == 200 else 1)"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 20s
    restart: unless-stopped
