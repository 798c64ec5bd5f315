# Quick start: `make demo` (main job) and `make test` (whole suite). Both build .venv themselves.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	# MAVProxy for its smoke test, without the map/camera modules' opencv and vtk (~850 MB).
	$(PY) -m pip install --quiet --no-deps 'MAVProxy>=1.8'
	$(PY) -m pip install --quiet pynmeagps defusedxml
	# nftables for the kernel-level neighbour-loss tests (root only; best effort: they skip without it).
	-if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && ! command -v nft >/dev/null; then \
		{ apt-get install -y -qq nftables || { apt-get update -qq && apt-get install -y -qq nftables; }; } \
		>/dev/null 2>&1 || echo "note: could not install nftables; the kernel-level loss tests will skip"; fi
	touch $(STAMP)

demo: $(STAMP)
	rm -rf runs/demo
	$(VENV)/bin/blf-fleet run configs/paper_3quads.yaml --out runs/demo

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) bench/control_step.py
	$(PY) bench/dynamics_step.py
	$(PY) bench/bus_roundtrip.py
	$(PY) bench/companion_latency.py
	$(PY) bench/plant_scale.py
	$(PY) bench/fleet_scale.py

clean:
	rm -rf $(VENV) runs .pytest_cache
