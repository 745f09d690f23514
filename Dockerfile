# emqa: the service with its shipped weights and embedded storage.
#   docker build -t emqa . && docker run -p 8000:8000 -v emqa-data:/data emqa
FROM python:3.11-slim-bookworm
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends \
        libegl1 libegl-mesa0 libgl1-mesa-dri sweethome3d-furniture gimp-data \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
# dependencies first, in a layer of their own that source changes do not invalidate
# (torch from PyTorch's CPU index: the PyPI wheel would pull a multi-GB CUDA build)
COPY pyproject.toml README.md ./
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu \
        "torch==2.13.0" \
    && python -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
print('\n'.join(x for x in d['dependencies'] if not x.startswith('torch')))" > /tmp/deps.txt \
    && pip install --no-cache-dir -r /tmp/deps.txt
COPY . .
RUN pip install --no-cache-dir --no-deps -e .
VOLUME /data
EXPOSE 8000
CMD ["emqa", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
