# snamd in a container: the simulated mission end to end by default. `snamd demo` starts the
# simulated autopilot (MuJoCo physics + a PX4-like MAVLink peer) and the snamd daemon as two
# processes talking MAVLink over loopback, in real time.
#   docker build -t snamd .
#   mkdir -p out && docker run --rm --user "$(id -u):$(id -g)" -v "$PWD/out:/data" snamd
#       (outputs in ./out/box; --user lets the container write to a folder you own)
#   docker run --rm -v snamd-data:/data snamd                       # a named volume instead
#   docker run --rm -v "$PWD/out:/data" snamd snamd sim --world corners --out /data/corners
FROM python:3.11-slim

# Open3D's wheel needs libusb (and OpenMP) to import; nothing else comes from Debian.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
 && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 snamd
WORKDIR /opt/snamd
COPY pyproject.toml README.md ./
COPY snamd ./snamd
COPY sim_bridge ./sim_bridge
COPY configs ./configs
RUN pip install --no-cache-dir --disable-pip-version-check '.[sim,viz]'

# /data belongs to snamd so a fresh named volume is writable; a bind mount keeps its host
# owner, hence --user above. Matplotlib's cache goes to /tmp so any --user works.
RUN mkdir /data && chown snamd:snamd /data
USER snamd
VOLUME ["/data"]
ENV MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib \
    PYTHONUNBUFFERED=1
# No HEALTHCHECK: the default command is a finite mission that exits with its status.
CMD ["snamd", "demo", "--world", "box", "--out", "/data/box"]
