# snamd in a container: the simulated mission end to end by default. `snamd demo` starts the
# simulated autopilot (MuJoCo physics + a PX4-like MAVLink peer) and the snamd daemon as two
# processes talking MAVLink over loopback, in real time (about 80 s).
#   docker build -t snamd .
#       (where python:3.11-slim cannot be pulled: sudo docker/make-base.sh, then add
#        --build-arg BASE=snamd-base:bookworm-py3.11; add --network host where Docker has
#        no bridge network)
#   mkdir -p out && docker run --rm --user "$(id -u):$(id -g)" -v "$PWD/out:/data" snamd
#       (outputs in ./out/box; --user lets the container write to a folder you own)
#   docker run --rm -v snamd-data:/data snamd                       # a named volume instead
#   docker run --rm --user "$(id -u):$(id -g)" -v "$PWD/out:/data" snamd \
#       snamd sim --world corners --out /data/corners               # lock-step, faster
# The daemon alone against an autopilot outside the container (the sim autopilot on the
# host, MAVLink on UDP 14540, arm feed 14561); missions go to ./out/missions/ (README:
# out/sim.yaml is configs/sim.yaml with wider stall limits for a loaded machine):
#   python -m sim_bridge.mavlink_autopilot --world box --truth-out out/truth &
#   docker run --rm --network host --user "$(id -u):$(id -g)" -v "$PWD/out:/data" snamd \
#       snamd run --config /data/sim.yaml        (or /opt/snamd/configs/sim.yaml)
# `docker stop` sends SIGTERM: the mission is stopped (Hold) and every file written.
ARG BASE=python:3.11-slim
FROM ${BASE}
LABEL org.snamd.image=1

# tini as PID 1: the kernel gives PID 1 no default signal actions, and the demo's children
# (and MAVSDK's mavsdk_server) must be reaped; tini forwards SIGTERM/SIGINT to snamd only,
# which then stops its own children in order (Hold first, the autopilot last).
RUN apt-get update \
 && apt-get install -y --no-install-recommends tini \
 && apt-get clean && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin

RUN useradd --create-home --uid 10001 snamd \
 && python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /opt/snamd

# Dependencies first, from the lock, in a layer that only pyproject.toml and constraints.txt
# invalidate (empty stand-in packages let pip resolve '.[sim,viz]' without the sources).
# pip verifies TLS against the base's CA store, so a CA added to the base is honoured (a
# TLS-intercepting proxy's: docker/make-base.sh copies the host's). pymavlink ships 20
# generated dialects twice (MAVLink 1 and 2, 88 MB); the sim autopilot imports only
# v20.common and mavutil defaults to ardupilotmega, so the other dialects are dropped.
COPY pyproject.toml constraints.txt ./
RUN mkdir snamd sim_bridge && touch README.md snamd/__init__.py sim_bridge/__init__.py \
 && if [ -f /etc/ssl/certs/ca-certificates.crt ]; then \
      export PIP_CERT=/etc/ssl/certs/ca-certificates.crt; fi \
 && pip install --no-cache-dir --disable-pip-version-check -c constraints.txt '.[sim,viz]' \
 && pip uninstall -y -q snamd \
 && rm -rf snamd sim_bridge README.md build ./*.egg-info \
 && cd "$(python3 -c 'import os, pymavlink; print(os.path.dirname(pymavlink.__file__))')" \
 && for f in dialects/v10/*.py dialects/v20/*.py; do \
      case "${f##*/}" in __init__.py|common.py|minimal.py|standard.py|ardupilotmega.py) ;; \
        *) m="${f##*/}"; rm "$f" "${f%/*}/__pycache__/${m%.py}".*.pyc ;; esac; done

COPY README.md ./
COPY snamd ./snamd
COPY sim_bridge ./sim_bridge
COPY configs ./configs
RUN pip install --no-cache-dir --disable-pip-version-check --no-deps . \
 && rm -rf build ./*.egg-info \
 && python3 -c "import snamd.cli, snamd.daemon, sim_bridge.mavlink_autopilot, mujoco, \
matplotlib; from pymavlink import mavutil"

# /data belongs to snamd so a fresh named volume is writable; a bind mount keeps its host
# owner, hence --user above. HOME is /tmp (writable for every uid) because a --user that is
# not in the image's passwd has HOME=/ and MAVSDK creates its cache dir under HOME.
RUN mkdir /data && chown snamd:snamd /data
USER snamd
VOLUME ["/data"]
WORKDIR /data
ENV HOME=/tmp \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib \
    PYTHONUNBUFFERED=1
ENTRYPOINT ["tini", "--"]
# No HEALTHCHECK: the default command is a finite mission that exits with its status.
CMD ["snamd", "demo", "--world", "box", "--out", "/data/box"]
