# wosplan daemon: the simulated three-robot cell behind HTTP + WebSocket on port 8080.
# Binding to 0.0.0.0 requires a token: pass WOSPLAN_TOKEN at run time, e.g.
#   docker run -e WOSPLAN_TOKEN=change-me -p 8080:8080 wosplan
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/wosplan
COPY pyproject.toml README.md ./
COPY wosplan ./wosplan
COPY configs ./configs
RUN pip install . \
    && useradd --create-home --uid 10001 wosplan
USER wosplan

EXPOSE 8080
# The token is read from the WOSPLAN_TOKEN environment variable; without one the daemon refuses to
# bind to anything but loopback, so the container exits with a clear message.
CMD ["wosplan", "serve", "--host", "0.0.0.0", "--port", "8080"]
