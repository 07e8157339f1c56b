# Shared by scripts/demo and scripts/test: make sure this machine can build
# and test vtp. Sourced, not executed. Installs missing Debian packages when
# run as root; otherwise prints the exact command and stops.

set -euo pipefail

# Debian packages the build and the tests need: a C toolchain for -sys
# crates, clang/libclang for bindgen, OpenCV for cameras and video files,
# libudev for the gamepad, and a headless Chromium that the demo test
# looks at the report with.
VTP_APT_PACKAGES=(build-essential pkg-config clang libclang-dev libopencv-dev libudev-dev chromium-headless-shell)

vtp_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

vtp_need_cargo() {
    if ! command -v cargo >/dev/null 2>&1; then
        if [ -x "$HOME/.cargo/bin/cargo" ]; then
            export PATH="$HOME/.cargo/bin:$PATH"
        else
            echo "vtp: cargo not found. Install Rust first:" >&2
            echo "  curl --proto '=https' --tlsv1.2 -sSf https://sh.rustup.rs | sh" >&2
            exit 1
        fi
    fi
}

vtp_need_apt_packages() {
    local missing=()
    local package
    for package in "${VTP_APT_PACKAGES[@]}"; do
        if ! dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed"; then
            missing+=("$package")
        fi
    done
    [ ${#missing[@]} -eq 0 ] && return 0
    if [ "$(id -u)" -eq 0 ]; then
        echo "vtp: installing ${missing[*]}" >&2
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq
        apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    else
        echo "vtp: missing Debian packages. Install them with:" >&2
        echo "  sudo apt-get install -y --no-install-recommends ${missing[*]}" >&2
        exit 1
    fi
}

# The Python peers of the benchmark are optional: without them the
# benchmark says it skipped them.
vtp_want_python_peers() {
    command -v python3 >/dev/null 2>&1 || return 0
    if ! python3 -c "import numpy, sklearn, threadpoolctl" >/dev/null 2>&1; then
        echo "vtp: installing the benchmark peers' Python packages (numpy, scikit-learn)" >&2
        python3 -m pip install --quiet numpy scikit-learn threadpoolctl >&2 ||
            echo "vtp: could not install them; run: python3 -m pip install numpy scikit-learn threadpoolctl" >&2
    fi
}
