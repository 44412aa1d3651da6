# The two commands of the README, and the set-up both call first.
.PHONY: setup demo test lint

setup:
	@tools/setup.sh

# The main job: simulate (or take a real KITTI sequence), convert to a bag, replay through
# the live node, score. Override with: make demo SEQ=/path/to/sequences/00 STEP=5
demo: setup
	@tools/demo.sh

test: setup
	@tools/run_tests.sh

lint: setup
	@.venv/bin/ruff check relato_core relato_ros relato_lab test tools
