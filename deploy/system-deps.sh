#!/bin/sh
# The Debian packages the build needs beyond Rust and Python: libclang, which the V4L2
# bindings (the `v4l2` feature of the onboard runtime) generate their FFI with.
set -eu
if dpkg -s libclang-dev >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" -eq 0 ]; then sudo=""; else sudo="sudo"; fi
echo "installing libclang-dev (for the V4L2 bindings)" >&2
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q libclang-dev >/dev/null ||
    { $sudo apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q libclang-dev >/dev/null; }
