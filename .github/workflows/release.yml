# Wheels and sdist for PyPI. Every platform's abi3 wheel (one wheel serves CPython >= 3.9) is
# built by maturin, checked (size, models inside, tags; auditwheel on Linux), installed into a
# fresh venv on its own kind of runner, and used to orient the sample cloud and run a short test
# subset; the sdist is built once from source. A tag v<version> matching Cargo.toml publishes
# everything to PyPI through trusted publishing (no token: PyPI trusts this workflow and the
# `pypi` environment, configured once on PyPI's side).
name: Release

on:
  push:
    tags: ["v*"]
  pull_request:
    paths:
      - ".github/workflows/release.yml"
      - "pyproject.toml"
      - "Cargo.toml"
      - "Cargo.lock"
      - "bench/wheel.py"
  workflow_dispatch:

permissions:
  contents: read

defaults:
  run:
    shell: bash

jobs:
  version:
    name: Tag, Cargo.toml and CHANGELOG agree
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v5
      - uses: actions/setup-python@v6
        with:
          python-version: "3.12"
      - name: Check the version
        env:
          REF_TYPE: ${{ github.ref_type }}
          REF_NAME: ${{ github.ref_name }}
        run: |
          python - <<'EOF'
          import os, re, sys, tomllib
          with open("Cargo.toml", "rb") as handle:
              version = tomllib.load(handle)["package"]["version"]
          print(f"Cargo.toml version: {version}")
          errors = []
          if os.environ["REF_TYPE"] == "tag" and os.environ["REF_NAME"] != f"v{version}":
              errors.append(f"tag {os.environ['REF_NAME']} does not match Cargo.toml's v{version}")
          with open("CHANGELOG.md", encoding="utf-8") as handle:
              changelog = handle.read()
          if not re.search(rf"^## \[{re.escape(version)}\]", changelog, re.M):
              errors.append(f"CHANGELOG.md has no '## [{version}]' entry")
          for error in errors:
              print(f"::error::{error}")
          sys.exit(1 if errors else 0)
          EOF

  wheels:
    name: Wheel ${{ matrix.platform.name }}
    needs: version
    runs-on: ${{ matrix.platform.runner }}
    timeout-minutes: 45
    strategy:
      fail-fast: false
      matrix:
        platform:
          - { name: linux-x86_64, runner: ubuntu-latest, target: x86_64, manylinux: "2_28" }
          - { name: linux-aarch64, runner: ubuntu-24.04-arm, target: aarch64, manylinux: "2_28" }
          - { name: macos-arm64, runner: macos-14, target: aarch64, manylinux: auto }
          - { name: macos-x86_64, runner: macos-15-intel, target: x86_64, manylinux: auto }
          - { name: windows-x86_64, runner: windows-latest, target: x64, manylinux: auto }
    steps:
      - uses: actions/checkout@v5
      - uses: actions/setup-python@v6
        with:
          python-version: "3.12"
      - name: Build the abi3 wheel
        uses: PyO3/maturin-action@v1
        with:
          target: ${{ matrix.platform.target }}
          # Linux: built inside the manylinux_2_28 container, so glibc 2.28 is the floor.
          manylinux: ${{ matrix.platform.manylinux }}
          args: --release --locked --strip --out dist
        env:
          MACOSX_DEPLOYMENT_TARGET: ${{ matrix.platform.target == 'aarch64' && '11.0' || '10.12' }}
      - name: auditwheel (Linux)
        if: runner.os == 'Linux'
        run: |
          python -m pip install "auditwheel>=6"
          python -m auditwheel show dist/*.whl
      - name: Check the wheel (under 20 MB, models and core inside, abi3, version)
        run: python bench/wheel.py --inspect dist/*.whl
      - uses: actions/upload-artifact@v6
        with:
          name: dist-${{ matrix.platform.name }}
          path: dist/*.whl
          if-no-files-found: error

  sdist:
    name: Source distribution (built once from source)
    needs: version
    runs-on: ubuntu-latest
    timeout-minutes: 30
    steps:
      - uses: actions/checkout@v5
      - uses: actions/setup-python@v6
        with:
          python-version: "3.12"
      - name: Build the sdist
        uses: PyO3/maturin-action@v1
        with:
          command: sdist
          args: --out dist
      - uses: dtolnay/rust-toolchain@stable
      - name: Install from the sdist (compiles the Rust core) and orient the sample cloud
        run: |
          python -m venv "$RUNNER_TEMP/sdist-env"
          "$RUNNER_TEMP/sdist-env/bin/python" -m pip install dist/*.tar.gz
          cd "$RUNNER_TEMP"
          "$RUNNER_TEMP/sdist-env/bin/dipole-rs-cli" --version
          "$RUNNER_TEMP/sdist-env/bin/dipole-rs-cli" "$GITHUB_WORKSPACE/data/sample/spot.ply" -o out.ply
      - uses: actions/upload-artifact@v6
        with:
          name: dist-sdist
          path: dist/*.tar.gz
          if-no-files-found: error

  test:
    name: Test ${{ matrix.platform.name }}, Python ${{ matrix.python }}
    needs: wheels
    runs-on: ${{ matrix.platform.runner }}
    timeout-minutes: 30
    strategy:
      fail-fast: false
      matrix:
        platform:
          - { name: linux-x86_64, runner: ubuntu-latest }
          - { name: linux-aarch64, runner: ubuntu-24.04-arm }
          - { name: macos-arm64, runner: macos-14 }
          - { name: macos-x86_64, runner: macos-15-intel }
          - { name: windows-x86_64, runner: windows-latest }
        python: ["3.13"]
        include:
          # The abi3 floor: the same wheel on the oldest supported Python.
          - platform: { name: linux-x86_64, runner: ubuntu-latest }
            python: "3.9"
    steps:
      - uses: actions/checkout@v5
      - uses: actions/setup-python@v6
        with:
          python-version: ${{ matrix.python }}
      - uses: actions/download-artifact@v7
        with:
          name: dist-${{ matrix.platform.name }}
          path: dist
      - name: Install the wheel into a fresh venv (binaries only, nothing compiled)
        run: |
          python -m venv "$RUNNER_TEMP/env"
          if [ "$RUNNER_OS" = Windows ]; then bin="$RUNNER_TEMP/env/Scripts"; else bin="$RUNNER_TEMP/env/bin"; fi
          echo "$bin" >> "$GITHUB_PATH"
          wheel=$(ls dist/*.whl)
          "$bin/python" -m pip install --only-binary :all: "${wheel}[test]"
      - name: Orient the sample cloud with the installed dipole-rs-cli
        working-directory: ${{ runner.temp }}
        run: |
          dipole-rs-cli --version
          dipole-rs-cli "$GITHUB_WORKSPACE/data/sample/spot.ply" -o out.ply
          python - <<'EOF'
          import sys
          from pathlib import Path
          import numpy as np
          import dipole_rs
          from dipole_rs.io import read_point_cloud
          assert Path(sys.prefix).resolve() in Path(dipole_rs.__file__).resolve().parents, dipole_rs.__file__
          cloud = read_point_cloud("out.ply")
          lengths = np.linalg.norm(cloud.normals.astype(np.float64), axis=1)
          assert len(cloud.points) == 20000 and np.allclose(lengths, 1, atol=1e-3), (len(cloud.points), lengths.min())
          print(f"dipole-rs {dipole_rs.__version__}: {len(cloud.points)} unit normals written")
          EOF
      - name: Short test subset against the installed wheel
        run: python -m pytest -q -p no:cacheprovider tests/test_cli.py tests/test_network.py tests/test_packaging.py

  publish:
    name: Publish to PyPI
    needs: [wheels, sdist, test]
    if: github.event_name == 'push' && startsWith(github.ref, 'refs/tags/v')
    runs-on: ubuntu-latest
    environment:
      name: pypi
      url: https://pypi.org/project/dipole-rs/
    permissions:
      id-token: write  # trusted publishing: PyPI accepts this run's OIDC token, no secret
    steps:
      - uses: actions/download-artifact@v7
        with:
          pattern: dist-*
          path: dist
          merge-multiple: true
      - name: List what is published
        run: ls -l dist
      - uses: pypa/gh-action-pypi-publish@release/v1
