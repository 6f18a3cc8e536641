# The two set-up commands of the README. Each creates or reuses .venv and installs what is missing.
.PHONY: demo test lint setup clean-cache

VENV ?= .venv
PORT ?= 8080

setup:
	@bash scripts/setup.sh

demo: setup
	$(VENV)/bin/spreg demo --port $(PORT)

test:
	@bash scripts/setup.sh --test
	$(VENV)/bin/python -m pytest

lint:
	@bash scripts/setup.sh --test  # ruff is in the test extra
	$(VENV)/bin/ruff check app tests bench

clean-cache:
	rm -rf "$${SPREG_CACHE:-$$HOME/.cache/spreg}"
