# The two commands of the README: `make main` (the thesis scenario, end to end) and
# `make test` (the test suite). Each creates .venv and installs the pinned project first.
# The interpreter: PY=... on the command line, else the first of these whose version is in
# pyproject's requires-python (3.11 to 3.13). A pyenv shim without its version fails the check.
PY_CANDIDATES := python3.11 python3.12 python3.13 python3
PY_IN_RANGE := import sys; sys.exit(not (3, 11) <= sys.version_info[:2] < (3, 14))
ifeq ($(origin PY),undefined)
PY := $(firstword $(foreach p,$(PY_CANDIDATES),$(shell $(p) -c '$(PY_IN_RANGE)' >/dev/null 2>&1 && echo $(p))))
endif
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: setup main test test-fast docs bench mutate soak

# The version is checked before anything is made, and a .venv made here whose install fails is
# removed, so that the next `make setup` starts afresh instead of reusing a broken one. An
# existing .venv of another version is refused with the command that removes it.
PY_VERSION := import platform; print(platform.python_version())
# uv installs the same pins as pip in about 13 s instead of 66 (a fresh .venv, caches warm);
# should it fail (no wheel, no index it can reach), pip does the install as before.
UV_VERSION := 0.13.15
$(STAMP): pyproject.toml
	@if test -x $(VENV)/bin/python; then \
	  $(VENV)/bin/python -c '$(PY_IN_RANGE)' >/dev/null 2>&1 || { echo "make: $(VENV)/ holds Python $$($(VENV)/bin/python -c '$(PY_VERSION)' 2>/dev/null || echo '(unknown)'), not 3.11-3.13; remove it (rm -rf $(VENV)) and run make setup again" >&2; exit 1; }; \
	  made=""; \
	else \
	  test -n "$(PY)" || { echo "make: no Python 3.11-3.13 found (tried $(PY_CANDIDATES)); install one or pass PY=/path/to/python3.x" >&2; exit 1; }; \
	  $(PY) -c '$(PY_IN_RANGE)' >/dev/null 2>&1 || { echo "make: PY=$(PY) is Python $$($(PY) -c '$(PY_VERSION)' 2>/dev/null || echo '(not runnable)'), not 3.11-3.13; pass PY=/path/to/python3.x" >&2; exit 1; }; \
	  echo "$(PY) -m venv $(VENV)"; \
	  $(PY) -m venv $(VENV) || { rm -rf $(VENV); exit 1; }; \
	  made=yes; \
	fi; \
	echo "$(VENV)/bin/uv pip install -e '.[test,docs]' (uv $(UV_VERSION); pip if uv cannot)"; \
	{ $(VENV)/bin/python -m pip install --quiet --disable-pip-version-check uv==$(UV_VERSION) \
	    && $(VENV)/bin/uv pip install --quiet --python $(VENV)/bin/python -e '.[test,docs]'; } \
	|| $(VENV)/bin/python -m pip install --quiet --disable-pip-version-check -e '.[test,docs]' || { \
	  if test -n "$$made"; then rm -rf $(VENV); echo "make: the install failed; the new $(VENV)/ is removed" >&2; fi; exit 1; }
	touch $(STAMP)

setup: $(STAMP)

# The thesis' chapter-2 scenario end to end over real processes (plant, controller, shim,
# recorder over Zenoh on loopback), recorded to MCAP, verified, analysed, audited and replayed to Rerun.
OUT ?= runs/main
NCS := $(VENV)/bin/ncs
main: $(STAMP)
	mkdir -p $(OUT)
	$(NCS) run ch2-event --seed 0 --out $(OUT) --overwrite
	$(NCS) run ch2-periodic --seed 0 --out $(OUT) --overwrite
	$(NCS) run ch2-event --seed 0 --loss 0.1 --run-id ch2-event-s0-lossy --out $(OUT) --overwrite
	$(NCS) run ch2-event --seed 0 --delay-ms 4 --loss 0.05 --compensate-steps 1 --run-id ch2-event-s0-delayed --out $(OUT) --overwrite
	$(NCS) verify $(OUT)/ch2-event-s0.mcap $(OUT)/ch2-periodic-s0.mcap $(OUT)/ch2-event-s0-lossy.mcap $(OUT)/ch2-event-s0-delayed.mcap
	$(NCS) analyze $(OUT)/ch2-periodic-s0.mcap $(OUT)/ch2-event-s0.mcap $(OUT)/ch2-event-s0-lossy.mcap $(OUT)/ch2-event-s0-delayed.mcap --plots $(OUT)/plots
	$(NCS) audit $(OUT)/ch2-event-s0.mcap $(OUT)/ch2-periodic-s0.mcap $(OUT)/ch2-event-s0-lossy.mcap $(OUT)/ch2-event-s0-delayed.mcap
	$(NCS) replay $(OUT)/ch2-periodic-s0.mcap $(OUT)/ch2-event-s0.mcap --rrd $(OUT)/ch2-side-by-side.rrd
	$(NCS) reproduce ch2 --seeds 0-9

# Everything but the wall-clock tests on two xdist workers with one BLAS thread each (the
# multi-process runs in virtual time are lock-step, so a loaded core only slows them, and a
# test that waits for a timeout or a signal only waits); then, one at a time, the tests
# marked wallclock: real-time runs, upper bounds on elapsed time, a machine-wide netns.
# Two workers, not three: with three, a fresh-clone CI run took 10 min 15 s and 16 min of CPU,
# against 8 min 55 s and 13 min with two (the node processes of three runs at once contend).
PYTEST := OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 $(VENV)/bin/python -m pytest
FAST_PARALLEL := $(PYTEST) -n 2 -m 'not slow'

test: $(STAMP)
	$(PYTEST) -n 2 -m 'not wallclock'
	$(VENV)/bin/python -m pytest -m wallclock

test-fast: $(STAMP)
	$(FAST_PARALLEL)

# The documentation site into build/docs/ (index.html): README as the landing page, docs/, the
# API reference from the docstrings (mkdocstrings), and the notebooks of docs/notebooks/
# executed and rendered. mkdocs runs --strict: a broken link or reference fails the build.
docs: $(STAMP)
	$(VENV)/bin/python docs/build_site.py

# The four printed benchmarks of `ncs bench NAME` (about 2 min: `replay` goes to 10^5 steps).
bench: $(STAMP)
	$(VENV)/bin/ncs bench decision
	$(VENV)/bin/ncs bench minmax
	$(VENV)/bin/ncs bench run
	$(VENV)/bin/ncs bench replay
	$(VENV)/bin/ncs bench wire
	$(VENV)/bin/ncs bench design

# Mutation testing: a fixed list of planted bugs in the core (tests/mutate.py), each run
# against the fast suite; prints the score and names the survivors (about 10-20 minutes).
mutate: $(STAMP)
	$(VENV)/bin/python tests/mutate.py

# Soak: one ncs run of 10^5 steps; the RSS of every process is sampled and must stay bounded,
# and the recording must verify (tests/soak.py; the run took 549 s on the shared 2-core machine, verify about as long).
soak: $(STAMP)
	$(VENV)/bin/python tests/soak.py --steps 100000
