# The stand-in for eclipse/zenoh (deploy/standins/build.sh): zenohd as a Python Zenoh session.
FROM python:3.11-slim
ARG ZENOH_VERSION
RUN pip install --no-cache-dir "eclipse-zenoh==${ZENOH_VERSION}"
COPY zenohd.py /zenohd
RUN chmod +x /zenohd
LABEL skytow.standin=python-zenoh-router
ENTRYPOINT ["/zenohd"]
CMD ["-c", "/etc/zenoh/router.json5"]
