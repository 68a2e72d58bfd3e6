# A slim image of the service: no torch, the bundled default model.
#   docker build -t hoitg . && docker run -p 8000:8000 hoitg
#   docker run -p 8000:8000 -v /path/to/bundle:/bundle -e HOITG_EXPORT_DIR=/bundle hoitg
# Lint: hadolint Dockerfile (the test suite runs it).

# build: the wheel, which carries the bundled default (so the image holds it once, in site-packages)
FROM python:3.11.11-slim-bookworm AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY hoitg ./hoitg
COPY model ./model
COPY service ./service
COPY exports ./exports
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM python:3.11.11-slim-bookworm
ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 HOITG_HOST=0.0.0.0 HOITG_PORT=8000
WORKDIR /app
# the locked dependencies first, in a layer of their own: a source edit does not reinstall them
COPY requirements/service.lock ./requirements/
RUN pip install --no-cache-dir -r requirements/service.lock
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir --no-deps /wheels/*.whl && rm -rf /wheels \
    && useradd --uid 10001 --no-create-home --shell /usr/sbin/nologin hoitg
USER 10001
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
  CMD ["python", "-c", "import os, sys, urllib.request; u = 'http://127.0.0.1:%s/readyz' % os.environ.get('HOITG_PORT', '8000'); sys.exit(0 if urllib.request.urlopen(u, timeout=4).status == 200 else 1)"]
CMD ["hoitg", "serve"]
