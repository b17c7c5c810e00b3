# gr-afar. `make demo` flies a whole simulated mission; `make test` runs the tests. Both set up first
# (scripts/setup.sh); `make build` / `make install` are the plain CMake build.
PY      := .venv/bin/python
STAMP   := .venv/.afar-setup
PYTEST  ?= $(PY) -m pytest
OUT     ?= out

.PHONY: setup test test-all demo bench build install clean

setup: $(STAMP)

$(STAMP): scripts/setup.sh requirements.txt $(wildcard apps/afar_*)
	bash scripts/setup.sh
	@touch $@

test: setup
	$(PYTEST) tests

# The slow checks too (marked `slow`): the long campaigns live in bench/ instead.
test-all: setup
	$(PYTEST) -m "slow or not slow" tests

demo: setup
	$(PY) apps/afar_sim --iq --preset default --seed 1 --out $(OUT)/demo

bench: setup
	$(PY) bench/run_all.py --out $(OUT)/bench

# The GNU Radio out-of-tree build (installs the package, the GRC blocks, the examples, the apps and the pinned PyPI
# packages under PREFIX): CMake only, no venv. The wheels come from .venv/wheelhouse when scripts/setup.sh made it,
# else pip fetches them from PyPI during the build (cmake/AfarPyDeps.cmake).
PREFIX ?= /usr/local
WHEELHOUSE ?= $(wildcard $(CURDIR)/.venv/wheelhouse)
build:
	cmake -S . -B build -DCMAKE_INSTALL_PREFIX=$(PREFIX) -DAFAR_WHEELHOUSE=$(WHEELHOUSE)
	cmake --build build

install: build
	cmake --install build

clean:
	rm -rf build out .pytest_cache
