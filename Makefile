# The two contract commands: `make run` and `make test`. Both build everything from nothing.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

RAW    := data/raw/creep
STORE  := data/processed/creep.h5
FIT    := results/fit
FMUS   := fmus

.PHONY: run test venv fmus clean bench

venv: $(STAMP)

# Pinned environment: pyproject pins the direct dependencies, requirements.lock the rest.
$(STAMP): pyproject.toml requirements.lock
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -c requirements.lock -e '.[test]'
	touch $@

# The bundled creep data set is generated, deterministically, from Table I.
$(RAW)/.complete: $(STAMP) params.yaml
	$(BIN)/lapcam make-creep-data --out $(RAW)
	touch $@

# Reingest when any raw file changes (a user's own CSV dropped into the folder included).
$(STORE): $(RAW)/.complete $(wildcard $(RAW)/*.csv)
	$(BIN)/lapcam ingest --raw $(RAW) --out $@

$(FIT)/parameters.csv: $(STORE) params.yaml
	$(BIN)/lapcam fit --data $(STORE) --out $(FIT)

fmus: $(STAMP)
	$(BIN)/lapcam export-fmus --out $(FMUS)

run: $(FIT)/parameters.csv
	$(BIN)/lapcam export-fmus --out $(FMUS) --parameters $(FIT)/parameters.csv
	@echo "Done: $(FIT)/creep_fit.png, $(FIT)/parameters.csv, $(FMUS)/*.fmu"

test: $(STAMP) fmus
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_fit.py

clean:
	rm -rf $(VENV) data/processed results $(FMUS)/*.fmu $(FMUS)/build $(RAW)
