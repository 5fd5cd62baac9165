# The two commands of the README: `make demo` (the main job) and `make test` (the whole suite).
# Both create and fill .venv on first use from nothing but the stock python3.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
export PYTHONPATH := $(CURDIR)
# never let ROS traffic leave this machine
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST

.PHONY: demo test lint bench clean mutation report-check

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	@# setuptools warns about every editable install (BuildBackendWarning); nothing to act on, so not shown
	PYTHONWARNINGS=ignore $(BIN)/python -m pip install -q -e '.[ros,dev]'
	touch $(STAMP)

demo: $(STAMP)
	ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-57} $(BIN)/python -m bess_dist_ctrl.studies.demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python bench/bench_core.py

# Mutation testing (issue 11), not part of `make test`: mutmut over the modules and tests named in pyproject.toml
# ([tool.mutmut]), in a copy of the checkout so that the mutants never touch the working tree. Prints the score.
MUTATION_DIR ?= /tmp/bess-dist-ctrl-mutation
mutation: $(STAMP)
	$(BIN)/python -m pip install -q $$($(BIN)/python -c "import tomllib; \
	    print(' '.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['optional-dependencies']['mutation']))")
	rm -rf $(MUTATION_DIR) && mkdir -p $(MUTATION_DIR)
	tar --exclude=./.venv --exclude=./bags --exclude=./out --exclude=./.git --exclude=./mutants \
	    --exclude=./.hypothesis -cf - . | tar -xf - -C $(MUTATION_DIR)
	cd $(MUTATION_DIR) && env -u PYTHONPATH HYPOTHESIS_PROFILE=mutation HYPOTHESIS_EXAMPLES_SCALE=0.34 \
	    $(CURDIR)/$(BIN)/mutmut run > mutmut.log 2>&1 || (tail -c 2000 mutmut.log; exit 1)
	cd $(MUTATION_DIR) && $(CURDIR)/$(BIN)/mutmut results --all true 2>/dev/null | awk -F': ' \
	    '{n[$$2]++; t++} END {for (s in n) printf "%-12s %d\n", s, n[s]; \
	     printf "score: %d killed of %d mutants (%.1f %%); surviving ones: cd $(MUTATION_DIR) && mutmut results\n", \
	     n["killed"], t, 100 * n["killed"] / t}'

# The report rendered in a real headless browser (issue 13 part 5), not part of `make test`: Debian's chromium
# (installed with apt-get if missing; needs root), the report rebuilt from the bags of `make demo` when they are
# there, then every image must load and nothing may be wider than a 1280 px window, nor than a 720 px one (an A4
# page's printable width); the full-page screenshots are saved beside the report.
REPORT_DIR ?= out/report
REPORT_BAGS ?= $(wildcard bags/static_*/metadata.yaml bags/day_*/metadata.yaml)
report-check: $(STAMP)
	@command -v chromium >/dev/null 2>&1 || { apt-get update -q && \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends chromium; }
	@if [ -n "$(REPORT_BAGS)" ]; then \
	    $(BIN)/python -m bess_dist_ctrl.compare $(dir $(REPORT_BAGS)) --out $(REPORT_DIR); \
	elif [ ! -f $(REPORT_DIR)/report.html ]; then \
	    echo "report-check: no bags in bags/ and no $(REPORT_DIR)/report.html: run make demo first" >&2; exit 2; fi
	$(BIN)/python -m bess_dist_ctrl.analysis.browser_check $(REPORT_DIR)/report.html \
	    --screenshot $(REPORT_DIR)/report_screenshot.png
	$(BIN)/python -m bess_dist_ctrl.analysis.browser_check $(REPORT_DIR)/report.html --window-width 720 \
	    --screenshot $(REPORT_DIR)/report_screenshot_720px.png

clean:
	rm -rf $(VENV) out
