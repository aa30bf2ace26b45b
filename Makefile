# All targets set themselves up on a fresh machine with only python3 and make.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export OPENBLAS_NUM_THREADS ?= 1
export MPLBACKEND ?= Agg

.PHONY: venv demo test test-slow docs notebooks lab bench bench-brittle bench-epm bench-phase bench-versus bench-sgr bench-fit figures figures-epm figures-sgr figures-sgr-planes figures-stability clean

venv: $(STAMP)

# the install compiles the native kernel (setup.py; JAXYIELD_NATIVE=0 make venv: without it)
$(STAMP): pyproject.toml setup.py $(wildcard jaxyield/_native/*.cc jaxyield/_native/*.h)
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,docs,posterior]'
	$(BIN)/python -m ipykernel install --sys-prefix --name python3 >/dev/null
	$(BIN)/python -m jaxyield._native
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python scripts/demo.py --out out

# two worker processes, one test file each at a time (files share compiled kernels); the
# slowest tests are listed at the end, to keep the suite within its 10 minutes
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --durations=12

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow -n 2 --dist loadfile

# the documentation site in site/ (warnings are errors): the generated pages first
docs: $(STAMP)
	$(BIN)/python tools/docs_pages.py
	NO_MKDOCS_2_WARNING=1 $(BIN)/python -m mkdocs build --strict --quiet

# execute every notebook at its small size and save it with its outputs (figures included)
notebooks: $(STAMP)
	$(BIN)/python tools/run_notebooks.py

# JupyterLab on the notebooks (installs the notebooks extra first)
lab: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[notebooks]'
	$(BIN)/python -m jupyter lab notebooks/

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_fluidity.py --seeds 10 --repeats 3

# fluidity fast scheme against the paper's at two brittle, slow points: 30 paper and 120 fast
# seeds each (about 100 min on one core; resumes an interrupted run): docs/benchmarks.md
bench-brittle: $(STAMP)
	$(BIN)/python benchmarks/bench_fluidity_brittle.py --seeds 30 --fast-seeds 120 --batch 15 --out out

bench-epm: $(STAMP)
	$(BIN)/python benchmarks/bench_epm.py --estimate-slow

# phase diagrams end to end in fresh processes (compilation included): Fig. 3, Fig. 5,
# scaling with points, devices and Dask workers, and the paper scheme's estimated cost
bench-phase: $(STAMP)
	$(BIN)/python benchmarks/bench_phase.py --out out

# Fig. 5, one EPM point and Fig. 3 end to end against an earlier commit (688610d; a worktree
# with its own venv under out/versus), one after the other: docs/benchmarks.md
bench-versus: $(STAMP)
	$(BIN)/python benchmarks/bench_versus.py --out out/bench_versus.md

figures: $(STAMP)
	$(BIN)/python scripts/fig2_fluidity.py --out out
	$(BIN)/python scripts/fig_si4_noise.py --out out
	$(BIN)/python scripts/fig3_fluidity.py --out out --quiet

# EPM Fig. 4 (25 runs) and Fig. 5 (81 runs) at the paper's N = 20, M = 80000, sharded over
# one JAX device a core; stored under out/fig*_pd as they finish (a rerun resumes)
figures-epm: $(STAMP)
	$(BIN)/python scripts/fig4_epm.py --out out --quiet
	$(BIN)/python scripts/fig5_epm.py --out out --quiet

# SGR: SI Figs. 3, 2 and 1 (quench, cooling, ageing at x = 0.3), our fast stepper, panel b at 4 seeds,
# at the paper's M = 80000: about 6, 4 and 3-7 min on 2 cores (docs/models/sgr.md)
figures-sgr: $(STAMP)
	$(BIN)/python scripts/fig_sgr.py --protocol quench --out out --quiet
	$(BIN)/python scripts/fig_sgr.py --protocol cool --out out --quiet
	$(BIN)/python scripts/fig_sgr.py --protocol age --out out --quiet

# SGR phase planes of the athermal protocols (7 x 7 points x 4 seeds, N = 20, M = 80000) as
# colour maps like Fig. 5: docs/sgr_{quench,cool}_plane.png; stores under out/ (a rerun resumes)
figures-sgr-planes: $(STAMP)
	$(BIN)/python scripts/fig_sgr_planes.py --protocol quench --out out --quiet
	$(BIN)/python scripts/fig_sgr_planes.py --protocol cool --out out --quiet

# SGR speed against error: the paper's scheme against ours, one case per protocol
bench-sgr: $(STAMP)
	$(BIN)/python benchmarks/bench_sgr.py --out out

# linear stability against the nonlinear runs: fluidity (Fig. 3's plane, the cutoff) and the
# athermal EPM and SGR (slow-shear force balance against each streamline's strain)
figures-stability: $(STAMP)
	$(BIN)/python scripts/fig_stability.py --out out
	$(BIN)/python scripts/fig_stability_epm.py --out out
	$(BIN)/jaxyield stability sgr --protocol quench --gdot 1e-2 --x0 1.5 --banded --plot out/stability_sgr_quench.png --json
	$(BIN)/jaxyield stability sgr --protocol cool --gdot 1e-2 --alpha 1e-2 --banded --plot out/stability_sgr_cool.png --json
	$(BIN)/python scripts/fig_stability_sgr_age.py --out out

# the overshoot gradient's cost against the forward solve, the Fig. 2c/2d fits, the EPM's and
# SGR's gradients and fits, a curve fit, and posteriors of curve fits (NUTS)
bench-fit: $(STAMP)
	$(BIN)/python benchmarks/bench_fit.py --out out
	$(BIN)/python benchmarks/bench_posterior.py --out out

clean:
	rm -rf $(VENV) out site .pytest_cache build jaxyield/_native/*.so
