# One image for every H-SURF process: `hsurf router|emulator|floater|agent ...` (see
# docker-compose.yml and docs/distributed.md). Build: docker build -t hsurf:local .
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg

WORKDIR /app

# Only what the package needs, so that edits to tests or docs do not invalidate the install layer.
COPY pyproject.toml README.md ./
COPY common ./common
COPY agent ./agent
COPY floater ./floater
COPY acoustic_channel_emulator ./acoustic_channel_emulator
COPY hsurf ./hsurf
RUN pip install .

# Scenario files are read at run time from the working directory (scenarios/compose.toml).
COPY scenarios ./scenarios

RUN useradd --create-home --uid 10001 hsurf \
    && mkdir -m 0700 /zenoh && chown hsurf:hsurf /zenoh
# /zenoh: the credentials and ACL `hsurf access` writes (docker-compose.yml's `zenoh` volume takes
# this folder's owner and mode, so the unprivileged user can write it and nobody else read it).
USER hsurf

# SIGTERM (docker stop) stops a node cleanly: thrust to zero, token and session closed, exit 0.
ENTRYPOINT ["hsurf"]
CMD ["--help"]
