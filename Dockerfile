# tissue: the viewer and the REST API on one port (8080), headless, in one container.
# Build: docker build -t tissue .   Run: docker run -p 8080:8080 -e TISSUE_TOKEN=... tissue
# then open http://HOST:8080/?token=... once in the browser (docs/exposure.md).
# (These development machines have no Docker engine; the image is kept simple and is not built in CI.)
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1

# Debian's chromium renders screenshots (tissue screenshot, GET /api/screenshot.png).
RUN apt-get update \
    && apt-get install -y --no-install-recommends chromium fonts-dejavu-core \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/tissue
COPY pyproject.toml README.md ./
COPY tissue ./tissue
COPY app ./app
COPY tools ./tools
COPY static ./static
# not editable: the static files install as package data (tissue.static); the app extra only
# (tools/ is copied because the distribution lists its package; its extra is not installed)
RUN pip install '.[app]'

RUN useradd --create-home --uid 1000 tissue
USER tissue
# numba's kernels compiled once here, by the user that serves, into a cache it owns: a new
# container's first drag then does not wait for them (docs/deploy.md; a host whose CPU
# differs from the builder's compiles them again on first use)
ENV NUMBA_CACHE_DIR=/home/tissue/.cache/numba
RUN python -c "from tissue.physics import fast; print(f'numba kernels compiled in {fast.warmup():.0f} s')"

EXPOSE 8080
# Refuses to start without a token: every request (viewer page, websocket, REST) needs it.
CMD ["sh", "-c", "if [ -z \"$TISSUE_TOKEN\" ]; then echo 'tissue: error: set TISSUE_TOKEN (docker run -e TISSUE_TOKEN=...): the container serves on 0.0.0.0' >&2; exit 2; fi; exec tissue serve --host 0.0.0.0 --headless --port 8080"]
