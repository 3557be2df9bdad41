# APE Tuner: one image for the server and the robot agents (`apetune server`, `apetune agent`).
# Build from the repository root:  docker build -f docker/Dockerfile -t apetune .
FROM python:3.11-slim

# open3d 0.20 links libusb, libGL/libEGL and X11 even when nothing is rendered; OpenCV and
# scikit-learn want glib and OpenMP. Without these the lo/vo systems fail to import.
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
      libusb-1.0-0 libgl1 libegl1 libx11-6 libglib2.0-0 libgomp1 \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
COPY pyproject.toml README.md ./
COPY perception ./perception
COPY tuner ./tuner
COPY service ./service
COPY robot_agent ./robot_agent
RUN pip install . && rm -rf /src

# Run as an unprivileged user; the SQLite default lives in its home (mount a volume there).
RUN useradd --create-home --uid 10001 apetune
USER apetune
WORKDIR /home/apetune
ENV APETUNE_DATABASE_URL=sqlite:////home/apetune/data/apetune.db

# 8000: REST API and web UI; 7447: Zenoh (agents connect here).
EXPOSE 8000 7447
ENTRYPOINT ["apetune"]
CMD ["--help"]
