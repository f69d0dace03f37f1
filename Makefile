# The harness's entry points.  `make help` lists them.
# demo (800 spheres, 5 probe points) is the default; small (1,000 spheres, 9 points) takes
# longer, almost all of it YADE (how long each takes: docs/performance.md).
SCENE   ?= demo
ENGINE  ?= yade
THREADS ?=
# Probe relaxations (gma.parallel): serial | local (a pool of WORKERS, default all cores) | dask
# (SCHEDULER=tcp://host:port, or a LocalCluster of WORKERS processes when empty).
# Default serial: at tiny and small a task's set-up (a yade start; a pma factorisation) costs
# more than its probe (make bench, docs/performance.md "Parallel probes"); use local or dask
# where one probe takes tens of seconds (YADE at paper scale).
EXECUTOR  ?= serial
WORKERS   ?=
SCHEDULER ?=
PYTHON  := .venv/bin/python
RUN     := runs/$(SCENE)
SUDO    := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
YADE    := yade
# Set-up is recorded in stamp files so that it runs once per machine state.
VENV_STAMP := .venv/.installed
YADE_STAMP := .venv/.yade-checked

.PHONY: help setup setup-python setup-yade setup-browser packing compact fit report report-only shear-modes study bench docs variation jamming jamming-periodic paths reference \
        ensemble test test-fast clean clean-runs
.DELETE_ON_ERROR:

help:
	@echo "make report  [SCENE=demo]           compact (both engines) -> fit -> report"
	@echo "make compact [SCENE=demo] [ENGINE=yade|pma] [THREADS=n] [EXECUTOR=serial|local|dask] [WORKERS=n] [SCHEDULER=tcp://host:port]"
	@echo "make ensemble SCENE=tiny SEEDS=\"1 2 3\" [SIZES=\"150 300\"] [ENGINE=pma|yade]  seeds and sizes, fitted and aggregated"
	@echo "make fit     [SCENE=demo] [ENGINE=yade|pma]"
	@echo "make report-only [SCENE=demo]       the report from whatever records exist now"
	@echo "make shear-modes [SCENE=demo] [ENGINE=yade|pma]  the run with slide-mode shear probes"
	@echo "make study   [SCENE=demo]           what accuracy costs in time"
	@echo "make variation [SCENE=demo]         sources of variation: seeds, 1e-9 R path, minimisers"
	@echo "make jamming [SCENE=demo] [ENGINE=pma|yade]  the jamming point of the run (bisection)"
	@echo "make jamming-periodic                 periodic jamming against the literature (docs/jamming.md)"
	@echo "make paths [SCENE=small] [RATIOS=\"0 0.5 1\"] [CONTAINERS=\"walls periodic\"] [SIZES=\"500 2000\"] [PATHS_SEEDS=\"2 3\"] [ENGINE=pma|yade]  other strain paths, the periodic cell, state functions"
	@echo "make bench [BENCH=quick]             speed figures (printed and runs/bench/bench.csv)"
	@echo "make docs                            docs/performance.md's tables from the existing CSVs"
	@echo "make test                            the whole test suite (what CI runs)"
	@echo "make packing [SCENE=demo]           the initial packing runs/<scene>/packing.npz"
	@echo "make setup                           venv from pyproject.toml, Debian's yade if missing"
	@echo "make clean | clean-runs              build files | also every run record"

setup: setup-python setup-yade setup-browser

setup-python: $(VENV_STAMP)
$(VENV_STAMP): pyproject.toml
	@test -x $(PYTHON) || { echo "setup: creating .venv"; python3 -m venv .venv; }
	@echo "setup: installing the pinned Python dependencies into .venv"
	@$(PYTHON) -m pip install --quiet --disable-pip-version-check -e ".[test,parallel]"
	@touch $@

setup-yade: $(YADE_STAMP)
$(YADE_STAMP): | $(VENV_STAMP)
	@if command -v $(YADE) >/dev/null 2>&1; then \
	  echo "setup: yade found at $$(command -v $(YADE))"; \
	else \
	  echo "setup: yade missing; installing Debian's yade (about a minute)"; \
	  $(SUDO) apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq yade >/dev/null && \
	  echo "setup: installed $$(command -v $(YADE))"; \
	fi
	@touch $@

# Debian's chromium: the report test opens report.html in a real (headless) browser.
BROWSER_STAMP := .venv/.browser-checked
setup-browser: $(BROWSER_STAMP)
$(BROWSER_STAMP): | $(VENV_STAMP)
	@if command -v chromium >/dev/null 2>&1; then \
	  echo "setup: chromium found at $$(command -v chromium)"; \
	else \
	  echo "setup: chromium missing; installing Debian's chromium (for the report's browser test)"; \
	  $(SUDO) apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq chromium >/dev/null && \
	  echo "setup: installed $$(command -v chromium)"; \
	fi
	@touch $@

packing: $(RUN)/packing.npz
$(RUN)/packing.npz: scenes/$(SCENE).toml | $(VENV_STAMP)
	$(PYTHON) -m gma packing $(SCENE) --out $@

# A finished engine run leaves runs/<scene>/<engine>/complete; an interrupted
# one resumes from its last complete step when the target runs again.
compact: $(RUN)/$(ENGINE)/complete
$(RUN)/yade/complete: scenes/$(SCENE).toml $(RUN)/packing.npz | $(YADE_STAMP)
	OPENBLAS_NUM_THREADS=1 $(YADE) -n -x $(if $(THREADS),-j$(THREADS)) yade_scripts/compact.py \
	  --scene scenes/$(SCENE).toml --packing $(RUN)/packing.npz --out $(RUN)/yade \
	  $(if $(THREADS),--threads $(THREADS)) --probe-executor $(EXECUTOR) \
	  $(if $(WORKERS),--probe-workers $(WORKERS)) $(if $(SCHEDULER),--scheduler $(SCHEDULER))
$(RUN)/pma/complete: scenes/$(SCENE).toml $(RUN)/packing.npz | $(VENV_STAMP)
	OMP_NUM_THREADS=1 $(PYTHON) -m gma.pma compact scenes/$(SCENE).toml --packing $(RUN)/packing.npz \
	  --out $(RUN)/pma --executor $(EXECUTOR) $(if $(WORKERS),--workers $(WORKERS)) \
	  $(if $(SCHEDULER),--scheduler $(SCHEDULER))

# fit.csv depends on the record's content, not only on `complete`: a resume or a repair that
# rewrites steps.csv, probes.csv or tangent.csv refits (and so remakes the report); --scene
# refuses a record of another scene hash.
fit: $(RUN)/$(ENGINE)/fit.csv
.SECONDEXPANSION:
$(RUN)/%/fit.csv: $(RUN)/%/complete $$(wildcard $(RUN)/$$*/steps.csv $(RUN)/$$*/probes.csv \
                  $(RUN)/$$*/tangent.csv) | $(VENV_STAMP)
	$(PYTHON) -m gma fit $(RUN)/$* --scene scenes/$(SCENE).toml

# The report of a scene from both engines' fit tables (each built when missing or stale).
# A single path is one sample: the report judges the claims against a seed ensemble of pma
# runs (REPORT_SEEDS, next to the scene's own seed; REPORT_SEEDS= for none) and shows what
# accuracy costs next to that spread (the quick study, reports/<scene>/study.csv).
ENGINES ?= yade pma
REPORT_SEEDS ?= 2 3 4 5 6 7 8
REPORT_STUDY ?= quick
REPORT  := reports/$(SCENE)/report.md
ENSEMBLE_STAMP := runs/.ensemble-$(SCENE)-$(subst $(eval) ,_,$(strip $(REPORT_SEEDS))).done
STUDY_CSV := reports/$(SCENE)/study.csv
report: $(REPORT)
$(REPORT): $(foreach e,$(ENGINES),$(RUN)/$(e)/fit.csv) $(if $(strip $(REPORT_SEEDS)),$(ENSEMBLE_STAMP)) \
           $(if $(REPORT_STUDY),$(STUDY_CSV)) $(wildcard analysis/*.py) | $(VENV_STAMP)
	$(PYTHON) -m analysis report $(SCENE) --runs runs --out reports
$(ENSEMBLE_STAMP): scenes/$(SCENE).toml | $(VENV_STAMP)
	OMP_NUM_THREADS=1 $(PYTHON) -m gma.ensemble $(SCENE) --seeds "$(REPORT_SEEDS)" --engine pma \
	  --executor serial --runs runs
	@touch $@
$(STUDY_CSV): $(foreach e,$(ENGINES),$(RUN)/$(e)/complete) | $(VENV_STAMP) $(YADE_STAMP)
	OMP_NUM_THREADS=1 $(PYTHON) -m gma study $(SCENE) --runs runs --out reports \
	  --mode $(REPORT_STUDY) --engines "$(ENGINES)"
# The report from whatever exists now (a missing engine or fit is stated in the report); the
# records kept in reference/ (make reference) stand in where runs/ has none.
report-only: | $(VENV_STAMP)
	$(PYTHON) -m analysis report $(SCENE) --runs runs reference --out reports
# Keep a scene's finished records as reference data in the repository: the CSVs, meta.json and
# member scene files of runs/<scene>/<engine> and runs/<scene>-seed<k>/<engine> (no contacts,
# no checkpoints).
REFERENCE_FILES := meta.json steps.csv probes.csv fit.csv tangent.csv tangent_check.csv complete
reference:
	@for d in runs/$(SCENE) runs/$(SCENE)-seed*; do \
	  [ -d "$$d" ] || continue; name=$$(basename $$d); \
	  for e in yade pma; do [ -f "$$d/$$e/fit.csv" ] || continue; \
	    mkdir -p reference/$$name/$$e; \
	    for f in $(REFERENCE_FILES); do [ -f "$$d/$$e/$$f" ] && cp "$$d/$$e/$$f" reference/$$name/$$e/; done; \
	    [ -f "$$d/scene.toml" ] && cp "$$d/scene.toml" reference/$$name/; \
	    echo "tables only (make reference): contacts and checkpoints are not kept" \
	      > reference/$$name/$$e/KEPT_WITHOUT_CONTACTS; \
	    echo "reference: $$d/$$e -> reference/$$name/$$e"; \
	  done; \
	done; du -sh reference/$(SCENE)* 2>/dev/null | tail -n 20

# What accuracy costs in time (gma.study): reports/<scene>/study.csv from the finished records.
# STUDY=quick: one probe point, a few settings.
# STUDY=yade-settings (SCENE=paper10): YADE's relaxation settings at the paper size from the
# kept state, reports/<scene>/yade_settings.{csv,md} (no record needed; the longest study).
# How long each takes: docs/performance.md (make docs renders the study tables there).
STUDY ?= default
study: $(if $(filter yade-settings,$(STUDY)),,$(foreach e,$(ENGINES),$(RUN)/$(e)/complete)) \
       | $(VENV_STAMP) $(YADE_STAMP)
	OMP_NUM_THREADS=1 $(PYTHON) -m gma study $(SCENE) --runs runs --out reports --mode $(STUDY) \
	  --engines "$(ENGINES)"

# The same run with shear probes in the other mode (issue 8): derived from the finished
# tilt record by re-probing its shear perturbations, then fitted: runs/<scene>-slide/<engine>/.
SHEAR_MODE ?= slide
shear-modes: runs/$(SCENE)-$(SHEAR_MODE)/$(ENGINE)/fit.csv
runs/$(SCENE)-$(SHEAR_MODE)/$(ENGINE)/fit.csv: $(RUN)/$(ENGINE)/fit.csv | $(VENV_STAMP)
	$(PYTHON) -m gma shear-modes $(RUN)/$(ENGINE) --mode $(SHEAR_MODE)
	$(PYTHON) -m gma fit runs/$(SCENE)-$(SHEAR_MODE)/$(ENGINE)
	$(PYTHON) -m gma sensitivity $(RUN)/$(ENGINE)
	$(PYTHON) -m gma sensitivity runs/$(SCENE)-$(SHEAR_MODE)/$(ENGINE)

# Ensembles (gma.ensemble): the study over seeds and packing sizes, each member in
# runs/<scene>-seed<s>[-n<N>]/ with its own scene.toml, fitted; the seed bands go into the
# report, the size effect into reports/<scene>/size_effect.{md,csv,png}.
SEEDS ?= 1 2 3
SIZES ?=
ENSEMBLE_ENGINE = $(if $(filter command line,$(origin ENGINE)),$(ENGINE),pma)
ensemble: | $(VENV_STAMP)
	OMP_NUM_THREADS=1 $(PYTHON) -m gma.ensemble $(SCENE) --seeds "$(SEEDS)" --sizes "$(SIZES)" \
	  --engine $(ENSEMBLE_ENGINE) --executor $(EXECUTOR) \
	  $(if $(WORKERS),--workers $(WORKERS)) $(if $(SCHEDULER),--scheduler $(SCHEDULER)) \
	  $(if $(PMA_PROBES),--pma-probes $(PMA_PROBES)) --runs runs
	$(PYTHON) -m analysis sizes $(SCENE) --engine $(ENSEMBLE_ENGINE)
	$(PYTHON) -m analysis report $(SCENE) --runs runs --out reports

# Beyond the die (gma.paths): the scene on the axisymmetric paths RATIOS (r = deps11/deps33) in
# each of CONTAINERS, at the base scene's volumes, and the die's walls/periodic pair at SIZES;
# members runs/<scene>-r<r>-<container>[-n<N>]/, exact tangent only (PMA_PROBES=relax for the
# relaxed probes between walls); reports/<scene>-paths/paths.md (paths, boundary effect, state
# functions, the out-of-sample prediction).
# PATHS_SEEDS: the die's pair at other packing seeds too (the boundary effect's seed spread);
# ENGINE=yade on the command line runs the members with YADE (reports/<scene>-paths-yade/).
RATIOS ?= 0 0.5 1
CONTAINERS ?= walls periodic
PATHS_SEEDS ?=
paths: | $(VENV_STAMP)
	OMP_NUM_THREADS=1 $(PYTHON) -m gma.paths $(SCENE) --ratios "$(RATIOS)" --containers "$(CONTAINERS)" \
	  --sizes "$(SIZES)" --seeds "$(PATHS_SEEDS)" --engine $(ENSEMBLE_ENGINE) \
	  $(if $(PMA_PROBES),--pma-probes $(PMA_PROBES)) --runs runs
	$(PYTHON) -m analysis paths-study $(SCENE) --ratios "$(RATIOS)" --containers "$(CONTAINERS)" \
	  --sizes "$(SIZES)" --seeds "$(PATHS_SEEDS)" --engine $(ENSEMBLE_ENGINE) --runs runs --out reports

# Sources of variation (gma.variation): other seeds, the same packing perturbed by 1e-9 R, and
# other minimisers (pma: scipy L-BFGS-B, FIRE), VARIATION_N members each; the report's
# "Sources of variation".
VARIATION_N ?= 4
variation: $(RUN)/pma/complete | $(VENV_STAMP)
	OMP_NUM_THREADS=1 $(PYTHON) -m gma.variation $(SCENE) --n $(VARIATION_N) --runs runs
	$(PYTHON) -m analysis report $(SCENE) --runs runs --out reports

# The jamming point of a run (gma.jamming): bisection on eps33 between its last unjammed and
# first jammed steps, to 1e-4; RUN_DIR/jamming.json, shown in the report's "Jamming".
jamming: $(RUN)/$(ENGINE)/complete | $(VENV_STAMP)
	OMP_NUM_THREADS=1 $(PYTHON) -m gma jamming $(RUN)/$(ENGINE)

# The jamming literature (gma.jamming_periodic, docs/jamming.md): frictionless Hertz spheres
# compressed isotropically in a periodic cube, phi_J, Z_J and the power-law exponents with
# intervals over the seeds; reports/jamming/ (resumable: complete (N, seed) are skipped, one
# in progress resumes after its last bisection trial or state, reports/jamming/progress/).
JAMMING_SIZES ?= 128,512,2048
JAMMING_SEEDS ?= 1,2,3,4
jamming-periodic: | $(VENV_STAMP)
	OMP_NUM_THREADS=1 $(PYTHON) -m gma.jamming_periodic --sizes $(JAMMING_SIZES) \
	  --seeds $(JAMMING_SEEDS) --out reports/jamming

# Speed figures (benchmarks/bench.py): BENCH=quick for pma tiny and small, YADE tiny and the
# paper-size YADE rate on fewer DEM steps; the default adds paper (from benchmarks/states) and
# 10,000 spheres (pma), YADE small and the YADE pool on runs/paper10. Then docs/performance.md's
# tables rendered from the CSVs (benchmarks/render_performance.py; make docs does only that).
BENCH ?= default
bench: | $(VENV_STAMP) $(YADE_STAMP)
	OMP_NUM_THREADS=1 $(PYTHON) benchmarks/bench.py $(if $(filter quick,$(BENCH)),--quick,\
	  --yade-runs paper10 --yade-run-dem-steps 1000 --yade-run-probes 2) \
	  --csv runs/bench/bench.csv
	$(PYTHON) benchmarks/render_performance.py

docs: | $(VENV_STAMP)
	$(PYTHON) benchmarks/render_performance.py

test: setup
	$(PYTHON) -m pytest -q

test-fast: setup-python
	$(PYTHON) -m pytest -q -m "not slow and not yade"

clean:
	rm -rf build *.egg-info .pytest_cache .hypothesis
	find . -name __pycache__ -type d -prune -exec rm -rf {} +

clean-runs: clean
	rm -rf runs reports
