#!/usr/bin/env bash
# Builds examples/c/control_loop.c with the system's C compiler against
# include/hdvpd.h and the static library, checks that the header also compiles as
# C++, and runs the loop with the given arguments (see control_loop.c; e.g.
# --iterations 20, --co-runner). Its last line is one JSON object.
set -euo pipefail
cd "$(dirname "$0")/../.."
target="${CARGO_TARGET_DIR:-target}"
# A no-op when the library is up to date (`cargo build --release -p hdvpd-capi`).
cargo build --release --locked --quiet -p hdvpd-capi
lib="$target/release/libhdvpd_capi.a"
out="$target/c-example"
mkdir -p "$out"
"${CC:-cc}" -std=c11 -O2 -Wall -Wextra -Werror -Iinclude examples/c/control_loop.c "$lib" \
  -lpthread -ldl -lm -o "$out/control_loop"
if command -v "${CXX:-c++}" >/dev/null; then
  echo '#include "hdvpd.h"
int main() { return hdvpd_abi_version() == HDVPD_ABI_VERSION ? 0 : 1; }' >"$out/abi.cpp"
  "${CXX:-c++}" -std=c++11 -Wall -Wextra -Werror -Iinclude "$out/abi.cpp" "$lib" -lpthread -ldl -lm \
    -o "$out/abi_cpp"
  "$out/abi_cpp"
fi
"$out/control_loop" "$@"
