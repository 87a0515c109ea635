# syntax=docker/dockerfile:1
# One image for both processes (twin-server and rt-controller); docker-compose.yml picks the
# command. Everything is configured through environment variables (TWIN_*, RT_*).
# Three stages: the dashboard's JavaScript libraries (npm, pinned by package-lock.json), the
# wheel (which carries machines/, plants/, migrations/ and those libraries), and a slim runtime
# that installs only the wheel. tests/test_wheel.py runs the same wheel outside the checkout.

FROM node:20-bookworm-slim AS dashboard
WORKDIR /src
COPY scripts/build-dashboard scripts/build-dashboard
COPY twin_server/dashboard/package.json twin_server/dashboard/package-lock.json twin_server/dashboard/
RUN bash scripts/build-dashboard \
    && test -f twin_server/dashboard/static/vendor/plotly.min.js

FROM python:3.11-slim-bookworm AS wheel
WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY shared shared
COPY twin_server twin_server
COPY rt_controller rt_controller
COPY machines machines
COPY plants plants
COPY migrations migrations
COPY --from=dashboard /src/twin_server/dashboard/static/vendor twin_server/dashboard/static/vendor
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /dist .

FROM python:3.11-slim-bookworm
COPY --from=wheel /dist /dist
RUN pip install --no-cache-dir /dist/*.whl && rm -rf /dist \
    && useradd --system --create-home --home-dir /var/lib/contour-twin contour
USER contour
WORKDIR /var/lib/contour-twin
# The SQLite default lives here (var/contour-twin.sqlite) when no TWIN_DATABASE_URL is set.
VOLUME ["/var/lib/contour-twin"]
EXPOSE 8000 48898
CMD ["twin-server"]
