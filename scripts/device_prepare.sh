#!/usr/bin/env bash
# Here, before a GPU call: download what scripts/device_train.sh installs on the GPU machine, which reaches
# no package index. .whl/ holds the Python 3.12 wheels the machine's image lacks (MuJoCo, pycocotools,
# defusedxml and theirs); .gl/ the EGL/GL loader packages for headless MuJoCo. Both are gitignored and
# travel with `carry` (about 15 MB together).
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ "${1:-}" == "-h" || "${1:-}" == "--help" ]]; then
    sed -n '2,5p' "$0" | sed 's/^# \{0,1\}//'
    exit 0
fi
PY="${PYTHON:-python3}"
rm -rf .whl .gl
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 -d .whl \
    mujoco==4.2.0 mujoco-core==4.2.0 pycocotools==2.0.11 defusedxml==0.7.1 glfw==2.11.1 PyOpenGL==4.0.0 \
    absl-py==2.5.1
mkdir -p .gl /tmp/amd64/partial
apt_opts=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64)
apt-get "${apt_opts[@]}" update -qq
(cd .gl && apt-get "${apt_opts[@]}" download -qq libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
du -sh .whl .gl
