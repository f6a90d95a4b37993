# lftrack: one image, entrypoint `lftrack`.
#
# Users:  docker build -t lftrack .                (python:3.11-slim, deps from PyPI)
# CI:     .ci/build-images                         (local debootstrap base, no registry,
#                                                   deps from a host-made wheelhouse)
#
# Build args:
#   BASE_IMAGE  any image with a CPython 3.11 `python3` that has venv/ensurepip:
#               python:3.11-slim (python3 in /usr/local/bin) or the local
#               lftrack-base:py3.11 (Debian's /usr/bin/python3 + python3-venv).
#   WHEELHOUSE  directory in the build context holding *.whl files. If it has
#               any, pip runs with --no-index --find-links (no network needed);
#               the default placeholder dir has none -> plain pip from PyPI.
#   LFTRACK_UID / LFTRACK_GID  id of the unprivileged runtime user.
#
# Works with the classic builder and with BuildKit (no BuildKit-only syntax).
ARG BASE_IMAGE=python:3.11-slim

########################################################################
FROM ${BASE_IMAGE} AS build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    PYTHONDONTWRITEBYTECODE=1

# Everything goes into a venv at /opt/venv: the same layout whether the base
# has python in /usr/local (official image) or /usr/bin (Debian). The final
# stage copies only this directory.
RUN python3 -c 'import sys; assert sys.version_info[:2] == (3, 11), sys.version' \
 && python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

ARG WHEELHOUSE=.ci/docker/no-wheelhouse
COPY ${WHEELHOUSE}/ /wheels/

# Dependencies only (cached until pyproject.toml or the wheelhouse changes).
WORKDIR /src
COPY pyproject.toml ./
RUN set -eu; \
    if ls /wheels/*.whl >/dev/null 2>&1; then \
        echo "installing from wheelhouse /wheels (offline)"; \
        export PIP_NO_INDEX=1 PIP_FIND_LINKS=/wheels; \
    fi; \
    # runtime deps + the build backend (so the package builds below without
    # an isolated build env; the runtime venv drops setuptools again)
    python -c 'import tomllib; d = tomllib.load(open("pyproject.toml", "rb")); print("\n".join(d["project"]["dependencies"] + d["build-system"]["requires"]))' \
        > /tmp/requirements.txt; \
    cat /tmp/requirements.txt; \
    pip install --only-binary=:all: -r /tmp/requirements.txt; \
    pip check

########################################################################
# The runtime copy of the deps venv: no installer/build tooling, no test
# suites of the big deps.
FROM build AS venv
RUN set -eu; \
    pip uninstall -y -q pip setuptools wheel 2>/dev/null || true; \
    rm -f /opt/venv/bin/pip* /opt/venv/bin/easy_install*; \
    sp=$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])'); \
    find "$sp" -depth -type d -name tests \
        \( -path '*/numpy/*' -o -path '*/scipy/*' -o -path '*/matplotlib/*' \
           -o -path '*/fontTools/*' -o -path '*/kiwisolver/*' -o -path '*/contourpy/*' \
           -o -path '*/numba/*' \) \
        -exec rm -rf {} +; \
    python -c 'import numpy, scipy, zenoh, msgpack, matplotlib.pyplot, numba'

########################################################################
# The package itself, without deps, into a separate prefix /pkgroot that the
# final stage merges into /opt/venv: a source change rebuilds only this small
# layer, not the ~300 MB deps layer. Keep the COPY list in sync with
# [tool.setuptools] packages in pyproject.toml.
FROM build AS pkg
COPY README.md ./
COPY lftrack ./lftrack
COPY agents ./agents
COPY transport ./transport
COPY scenarios ./scenarios
RUN set -eu; \
    pip install --no-index --no-deps --no-build-isolation --no-compile --prefix /pkgroot . ; \
    sp=/pkgroot/lib/python3.11/site-packages; \
    test -d "$sp" && test -x /pkgroot/bin/lftrack; \
    head -n1 /pkgroot/bin/lftrack | grep -qx '#!/opt/venv/bin/python3*'; \
    # bytecode with the final paths (/opt/venv/...) for tracebacks
    python -m compileall -q --invalidation-mode checked-hash -s /pkgroot -p /opt/venv "$sp"

########################################################################
FROM ${BASE_IMAGE}

ARG LFTRACK_UID=1000
ARG LFTRACK_GID=1000

# Unprivileged runtime user (useradd exists in both python:3.11-slim and the
# debootstrap base: `passwd` is Priority: required in Debian).
RUN groupadd --gid "${LFTRACK_GID}" lftrack \
 && useradd --uid "${LFTRACK_UID}" --gid lftrack --create-home --home-dir /home/lftrack \
        --shell /usr/sbin/nologin lftrack \
 && mkdir -p /runs && chown lftrack:lftrack /runs

COPY --from=venv /opt/venv /opt/venv

ENV PATH=/opt/venv/bin:$PATH \
    VIRTUAL_ENV=/opt/venv \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLBACKEND=Agg \
    LANG=C.UTF-8

USER lftrack
WORKDIR /home/lftrack
# Warm matplotlib's font cache once at build time instead of at every
# container start.
RUN python -c 'import matplotlib.pyplot'

ENTRYPOINT ["lftrack"]
CMD ["--help"]

# Last: the only layers that change with the source. The batched engine's loops, and its compiled tick of the paper's
# first-order algorithm, are compiled once here (numba's cache, and the generated module in ~/.cache/lftrack/kernels),
# so that a batched run in a container does not start by compiling them (~15-25 s); other algorithms compile on
# first use. numba reads a cache only where it may write: run as another user or read-only, a container compiles
# them again (in every process).
COPY --from=pkg /pkgroot/ /opt/venv/
RUN lftrack run paper-first-order --virtual --engine batch --duration 0.05 --out /tmp/warm >/dev/null \
 && rm -rf /tmp/warm
