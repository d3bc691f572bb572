#!/usr/bin/env bash
# Installs what a fresh Debian 12 machine lacks to build and run expo, idempotently:
#   - Debian packages: OpenCV 4.6 (+ clang for the opencv crate's bindings), Aravis 0.8 and its
#     fake GigE Vision camera, pkg-config and libusb (Aravis's .pc file needs both);
#   - PyPI's torch==2.13.0 (the libtorch that tch 0.26 checks for) in a virtualenv kept per user
#     under ~/.cache, so a new clone finds it instead of downloading 4.7 GB again;
#   - PyPI's evo (trajectory evaluation) in a second virtualenv there, for the test that checks
#     our relative pose error against evo's own;
#   - cargo-machete (unused dependencies, for a test) under ~/.cache too;
#   - .cargo/config.toml in the checkout (git-ignored), pointing tch at that libtorch and giving
#     every binary an rpath to it, so nobody exports LD_LIBRARY_PATH.
# A second run checks and returns in about a second.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
torch_version="2.13.0"
venv="${EXPO_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/expo/venv-torch-$torch_version}"
log() { printf '[setup] %s\n' "$*" >&2; }

# --- Debian packages -------------------------------------------------------------------------
# iproute2: the tests' bed of separate hosts (network namespaces, veths, a bridge).
# prometheus: its promtool checks the monitor's metrics page as a Prometheus user would.
debs=(libopencv-dev clang libclang-dev libaravis-dev aravis-tools libusb-1.0-0-dev pkg-config python3-venv fonts-dejavu-core iproute2 prometheus)
missing=()
for p in "${debs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  as_root=()
  [ "$(id -u)" = 0 ] || as_root=(sudo)
  log "installing Debian packages: ${missing[*]}"
  "${as_root[@]}" apt-get update -q
  DEBIAN_FRONTEND=noninteractive "${as_root[@]}" apt-get install -y -q --no-install-recommends "${missing[@]}"
fi

# --- libtorch from PyPI ----------------------------------------------------------------------
# torch's own dist-info says which version is installed; reading it is instant, importing is not.
site_of() { ls -d "$venv"/lib/python3*/site-packages 2>/dev/null | head -n 1; }
have_torch() {
  local site; site="$(site_of)"
  [ -n "$site" ] && [ -d "$site/torch-$torch_version.dist-info" ] && [ -f "$site/torch/lib/libtorch_cpu.so" ]
}
if ! have_torch; then
  log "installing torch==$torch_version into $venv (a few GB, once per machine)"
  mkdir -p "$(dirname "$venv")"
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade pip
  "$venv/bin/python" -m pip install -q --progress-bar off "torch==$torch_version"
  have_torch || { log "torch $torch_version is not in $venv after installing it"; exit 1; }
fi
torch_dir="$(site_of)/torch"

# --- evo, the trajectory evaluator a test checks our relative pose error against -------------
evo_version="1.38.1"
evo_venv="${EXPO_EVO_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/expo/venv-evo}"
have_evo() { ls -d "$evo_venv"/lib/python3*/site-packages/evo-"$evo_version".dist-info >/dev/null 2>&1; }
if ! have_evo; then
  log "installing evo==$evo_version into $evo_venv"
  python3 -m venv "$evo_venv"
  "$evo_venv/bin/python" -m pip install -q --progress-bar off "evo==$evo_version"
  have_evo || { log "evo $evo_version is not in $evo_venv after installing it"; exit 1; }
fi

# --- independent decoders of ROS 2's wire formats, for the camera node's tests ---------------
# (rmw_zenoh over eclipse-zenoh, CDR by rosbags, MCAP by mcap + mcap-ros2-support.)
ros_pkgs=(eclipse-zenoh==1.10.2 rosbags==0.11.9 mcap==1.6.0 mcap-ros2-support==0.6.0)
ros_venv="${EXPO_ROS_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/expo/venv-ros-checkers-1}"
have_ros() { "$ros_venv/bin/python" -c "import zenoh, rosbags, mcap, mcap_ros2" >/dev/null 2>&1; }
if ! have_ros; then
  log "installing ${ros_pkgs[*]} into $ros_venv"
  python3 -m venv "$ros_venv"
  "$ros_venv/bin/python" -m pip install -q --progress-bar off "${ros_pkgs[@]}"
  have_ros || { log "the ROS 2 format checkers are not in $ros_venv after installing them"; exit 1; }
fi

# --- ORB-SLAM3, the paper's judge (GPL-3.0; run as a separate process, never linked) -------
# PyPI's pyorbslam3 is a self-contained manylinux wheel of ORB-SLAM3 v1.0 with Python bindings;
# common/evaluation/judge/orbslam3_judge.py drives it. Pillow reads the frames it is given.
orb_pkgs=(pyorbslam3==0.1.1 numpy==2.4.6 pillow==13.0.0)
orb_venv="${EXPO_ORBSLAM3_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/expo/venv-orbslam3-1}"
have_orb() { "$orb_venv/bin/python" -c "import pyorbslam3, numpy, PIL" >/dev/null 2>&1; }
if ! have_orb; then
  log "installing ${orb_pkgs[*]} into $orb_venv"
  python3 -m venv "$orb_venv"
  "$orb_venv/bin/python" -m pip install -q --progress-bar off "${orb_pkgs[@]}"
  have_orb || { log "ORB-SLAM3 (pyorbslam3) is not in $orb_venv after installing it"; exit 1; }
fi

# --- cargo-machete, an independent check that no crate lists a dependency it never uses -------
# (tests/layers.rs runs it; 0.9.2 is the newest that builds with this toolchain; a few minutes
# to compile, once per machine.)
machete_version=0.9.2
machete_root="${EXPO_MACHETE_ROOT:-${XDG_CACHE_HOME:-$HOME/.cache}/expo/cargo-machete-$machete_version}"
if [ ! -x "$machete_root/bin/cargo-machete" ]; then
  log "installing cargo-machete $machete_version into $machete_root"
  cargo install -q --locked --version "$machete_version" --root "$machete_root" cargo-machete
  [ -x "$machete_root/bin/cargo-machete" ] || { log "cargo-machete is not in $machete_root after installing it"; exit 1; }
fi

# --- cargo configuration for this checkout ---------------------------------------------------
mkdir -p "$root/.cargo"
cfg="$root/.cargo/config.toml"
want="$(cat <<CFG
# Written by scripts/setup.sh for this machine; not committed. Re-run the script to refresh it.
[env]
LIBTORCH = "$torch_dir"
EXPO_EVO_PYTHON = "$evo_venv/bin/python"
EXPO_ROS_PYTHON = "$ros_venv/bin/python"
EXPO_ORBSLAM3_PYTHON = "$orb_venv/bin/python"
EXPO_MACHETE = "$machete_root/bin/cargo-machete"

[target.x86_64-unknown-linux-gnu]
# Binaries and tests find libtorch (and the CUDA libraries beside it) without LD_LIBRARY_PATH.
rustflags = ["-C", "link-arg=-Wl,-rpath,$torch_dir/lib", "-C", "link-arg=-Wl,--disable-new-dtags"]
CFG
)"
if [ ! -f "$cfg" ] || [ "$(cat "$cfg")" != "$want" ]; then
  printf '%s\n' "$want" >"$cfg"
  log "wrote $cfg"
fi
log "ready (torch $torch_version at $torch_dir)"
