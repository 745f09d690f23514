# emqa: the service with its shipped weights and embedded storage.
FROM python:3.11-slim-bookworm
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends \
        libegl1 libegl-mesa0 libgl1-mesa-dri sweethome3d-furniture gimp-data \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY . /app
RUN pip install --no-cache-dir -e . --extra-index-url https://download.pytorch.org/whl/cpu
VOLUME /data
EXPOSE 8000
CMD ["emqa", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
