# One image for every skytow node and the orchestrator (docker-compose.yml).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLCONFIGDIR=/tmp/matplotlib

WORKDIR /app

# The dependencies first, from pyproject.toml alone, so editing the code keeps this layer.
# In the same layer (so it never ships), what no container uses: the Rerun viewer binary
# (rerun_cli, 280 MB: the nodes only write .rrd files; view them with `skytow view` on the
# host) and the packages' own test suites (62 MB).
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt \
    && site="$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" \
    && rm -rf "$site/rerun_cli" "$(command -v rerun)" \
    && find "$site" -depth -type d -name tests -path "*/numpy/*" -exec rm -rf {} + \
    && find "$site" -depth -type d -name tests -path "*/scipy/*" -exec rm -rf {} + \
    && find "$site" -depth -type d -name tests -path "*/pyarrow/*" -exec rm -rf {} + \
    && find "$site" -depth -type d -name tests -path "*/matplotlib/*" -exec rm -rf {} + \
    && rm -f /tmp/requirements.txt

# Then the project itself. Editable, so the scenarios/ folder next to the packages is found
# (system/scenario.py looks for the shipped scenarios there, installed as skytow.scenarios).
COPY . .
RUN pip install --no-deps -e .

# Not root: docker-compose.yml gives each node service a user of its own (its secret file is
# readable by that user only); this is the default for anything else.
USER 10000:10000
CMD ["skytow", "--help"]
