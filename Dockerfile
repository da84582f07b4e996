# snamd in a container: the simulated mission (lock-step core + MuJoCo physics) by default.
#   docker build -t snamd .
#   docker run --rm -v "$PWD/out:/data" snamd                       # box, outputs in ./out/box
#   docker run --rm -v "$PWD/out:/data" snamd snamd sim --world corners --out /data/corners
FROM python:3.11-slim

# Open3D's wheel needs libusb to import; nothing else comes from Debian.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
 && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 snamd
WORKDIR /opt/snamd
COPY pyproject.toml README.md ./
COPY snamd ./snamd
COPY sim_bridge ./sim_bridge
RUN pip install --no-cache-dir '.[sim,viz]'

USER snamd
VOLUME ["/data"]
ENV MPLBACKEND=Agg
CMD ["snamd", "sim", "--world", "box", "--out", "/data/box"]
