# GitHub Actions: a project's own drone-software tests against a simulated PX4 / ArduPilot.
# The simulator is this package (pip, seconds); no SITL build. Copy to .github/workflows/sim.yml.
name: sim-tests

on: [push, pull_request]

jobs:
  sim:
    runs-on: ubuntu-latest          # 2 cores: budget about 15 s per take-off/land test at --sim-speed 4
    timeout-minutes: 20
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
          cache: pip
      # the simulator: a checkout of the companion-touch repository (its scenarios are read from
      # its configs/ directory), installed editable; the plugin (pytest11 entry point
      # sim.pytest_plugin) comes with it, MAVSDK and pymavlink as its dependencies
      - uses: actions/checkout@v4
        with:
          repository: ${{ vars.COMPANION_TOUCH_REPO }}   # owner/name of the simulator's repository
          path: companion-touch
      - name: install the simulator and the project
        run: |
          pip install -e ./companion-touch pytest pytest-timeout
          pip install -e .
      # the first start compiles the physics kernel with numba (~20 s); keep its cache between runs
      - uses: actions/cache@v4
        with:
          path: companion-touch/sim/__pycache__
          key: numba-${{ runner.os }}-py311-${{ hashFiles('companion-touch/sim/kernel.py') }}
      - name: tests against the simulated vehicle
        run: pytest -ra --sim-speed 4 --junitxml=report.xml --ignore=companion-touch tests
      - name: keep the simulators' logs, truth and tlogs of a failed run
        if: failure()
        uses: actions/upload-artifact@v4
        with:
          name: sim-runs
          path: /tmp/pytest-of-*/pytest-*/sim*/
          retention-days: 7
