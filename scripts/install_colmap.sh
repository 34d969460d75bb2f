#!/usr/bin/env bash
# Installs COLMAP, the structure-from-motion program `lamvs reconstruct` runs for the
# cameras (feature_extractor, exhaustive_matcher, mapper, model_converter; CPU SIFT is
# enough, no GPU or CUDA is needed).
#
#   scripts/install_colmap.sh            # as root, or as a user with sudo
#
# Debian / Ubuntu: the distribution's package (`apt-get install -y colmap`; Debian 12 and
# Ubuntu 22.04 ship COLMAP 3.7-3.8, which lamvs reads). Elsewhere it prints what to do and
# exits 1:
#   Fedora / RHEL:  dnf install colmap (Fedora), or build from source
#   Arch:           pacman -S colmap (extra) or the AUR's colmap
#   macOS:          brew install colmap
#   Windows:        the release zip from https://github.com/colmap/colmap/releases
#   conda:          conda install -c conda-forge colmap
#   source:         https://colmap.github.io/install.html
# then `colmap -h` must work, or pass the binary with `lamvs reconstruct --colmap PATH`.
set -euo pipefail

if command -v colmap >/dev/null 2>&1; then
  echo "colmap is already installed: $(command -v colmap)"
  colmap -h 2>/dev/null | grep -m1 -i 'colmap' || true
  exit 0
fi

as_root() {
  if [ "$(id -u)" -eq 0 ]; then
    "$@"
  elif command -v sudo >/dev/null 2>&1; then
    sudo "$@"
  else
    echo "error: installing packages needs root; run this script as root or install sudo" >&2
    exit 1
  fi
}

if command -v apt-get >/dev/null 2>&1; then
  as_root apt-get update
  # Headless machines: no recommends (no desktop, no CUDA toolkit).
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends colmap
elif command -v dnf >/dev/null 2>&1 && dnf info colmap >/dev/null 2>&1; then
  as_root dnf install -y colmap
elif command -v brew >/dev/null 2>&1; then
  brew install colmap
else
  cat >&2 <<'EOF'
error: no package manager this script knows has COLMAP here. Install it by hand:
  Arch:     pacman -S colmap   (or the AUR's colmap)
  conda:    conda install -c conda-forge colmap
  Windows:  the release zip from https://github.com/colmap/colmap/releases
  source:   https://colmap.github.io/install.html
then check `colmap -h`, or pass the binary with `lamvs reconstruct --colmap PATH`.
EOF
  exit 1
fi

if ! command -v colmap >/dev/null 2>&1; then
  echo "error: the package installed but \`colmap\` is not on PATH" >&2
  exit 1
fi
echo "installed $(command -v colmap)"
colmap -h 2>/dev/null | grep -m1 -i 'colmap' || true
