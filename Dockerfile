# A slim image of the service: no torch, the bundled default model.
#   docker build -t hoitg . && docker run -p 8000:8000 hoitg
#   docker run -p 8000:8000 -v /path/to/bundle:/bundle -e HOITG_EXPORT_DIR=/bundle hoitg
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 HOITG_HOST=0.0.0.0 HOITG_PORT=8000
WORKDIR /app
# the locked dependencies first: a source edit does not reinstall them
COPY requirements/service.lock ./requirements/
RUN pip install -r requirements/service.lock
COPY pyproject.toml README.md ./
COPY hoitg ./hoitg
COPY model ./model
COPY service ./service
COPY exports ./exports
RUN pip install --no-deps . && useradd -m hoitg
USER hoitg
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
  CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status == 200 else 1)"
CMD ["hoitg", "serve"]
