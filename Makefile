# Two commands set everything up on a fresh machine:
#   make demo   - install into .venv and rebase the bundled AndyLow into Andy.x3d
#   make test   - install into .venv (with the test extras) and node_modules, and run the tests
# and one more runs the live system: make live (sim -> serve -> the browser viewer).
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: demo live test model golden bench clean viewer

# editable_mode=compat: a path entry instead of an import hook, which cost 20 ms of every command's start-up.
# The packages' bytecode is compiled after, on every core (pip compiles on one: 12 s of the 26 s install,
# 6 s this way); a file that does not compile is left to Python to read as source, as pip leaves it.
$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --no-compile -e '.[test,bench]' --config-settings editable_mode=compat
	$(PY) -m compileall -q -j 0 $(VENV)/lib hanim_tools >/dev/null || true
	touch $@

# The viewer's X_ITE too, so that hanim-view Andy.x3d works right after.
demo: $(VENV)/.installed node_modules/.package-lock.json
	$(VENV)/bin/hanim-rebase models/AndyLow.wrl -o Andy.x3d --report

# X_ITE for the browser viewer, exactly as package-lock.json pins it.
node_modules/.package-lock.json: package.json package-lock.json
	npm ci --no-audit --no-fund

viewer: node_modules/.package-lock.json

# make live PORT=7100 SENSOR_PORT=8100 HTTP_PORT=8180 for other ports (another server on 7000, say)
PORT ?= 7000
SENSOR_PORT ?= 8000
HTTP_PORT ?= 8080
live: $(VENV)/.installed node_modules/.package-lock.json
	$(VENV)/bin/hanim-demo --port $(PORT) --sensor-port $(SENSOR_PORT) --http-port $(HTTP_PORT)

# Three workers (pytest-xdist) on two cores: most tests wait on sockets and processes. The browser tests
# are one group (--dist loadgroup; tests/conftest.py), run by one worker one at a time.
test: $(VENV)/.installed node_modules/.package-lock.json
	$(PY) -m compileall -q hanim_tools
	$(PY) -m pytest -n 3 --dist loadgroup

# Regenerate the bundled model and the golden files after a deliberate change.
model: $(VENV)/.installed
	$(PY) models/make_andylow.py

golden: $(VENV)/.installed
	$(VENV)/bin/hanim-rebase models/AndyLow.wrl -o tests/golden/Andy.x3d
	$(VENV)/bin/hanim-rebase models/AndyLow.wrl -o tests/golden/Andy.usda

bench: $(VENV)/.installed
	$(PY) bench/bench_rebase.py
	$(PY) bench/bench_orientation.py
	$(PY) bench/bench_throughput.py
	$(PY) bench/bench_fanout.py
	$(PY) bench/bench_viewer.py
	$(PY) bench/bench_nats.py

clean:
	rm -rf $(VENV) node_modules Andy.x3d Andy.usda build *.egg-info
