# Every push and pull request: the project's own checks (.ci/run: cargo test, then pytest,
# which includes the actionlint check of these workflows), and the locally built Linux wheel
# timed from a fresh venv with no Rust toolchain on PATH (bench/wheel.py).
name: CI

on:
  push:
    branches: [main]
  pull_request:
  workflow_dispatch:

permissions:
  contents: read

concurrency:
  group: ci-${{ github.workflow }}-${{ github.ref }}
  cancel-in-progress: true

defaults:
  run:
    shell: bash

jobs:
  test:
    name: .ci/run (cargo test + pytest)
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v5
      - uses: actions/setup-python@v6
        with:
          python-version: "3.11"
      - uses: dtolnay/rust-toolchain@stable
      - name: Tests (the README's test command)
        run: bash .ci/run

  wheel:
    name: Linux wheel (zig, manylinux_2_28) and a timed fresh install
    runs-on: ubuntu-latest
    timeout-minutes: 30
    steps:
      - uses: actions/checkout@v5
      - uses: actions/setup-python@v6
        with:
          python-version: "3.11"
      - uses: dtolnay/rust-toolchain@stable
      - name: Install the release tools (the `release` extra of pyproject.toml)
        run: |
          python - > "$RUNNER_TEMP/release-requirements.txt" <<'EOF'
          import tomllib
          with open("pyproject.toml", "rb") as handle:
              extras = tomllib.load(handle)["project"]["optional-dependencies"]
          print("\n".join(extras["release"]))
          EOF
          python -m pip install -r "$RUNNER_TEMP/release-requirements.txt"
      - name: Build the wheel, install it offline without Rust, orient the sample cloud
        run: python bench/wheel.py --out-dir dist --no-write
      - uses: actions/upload-artifact@v6
        with:
          name: ci-wheel-linux-x86_64
          path: dist/*.whl
          if-no-files-found: error
