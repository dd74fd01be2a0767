#!/usr/bin/env bash
# Builds examples/c/control_loop.c with the system's C compiler against
# include/hdvpd.h and the static library, and examples/c/plan_node.cpp with the C++
# compiler (where there is one), and runs the loop with the given arguments (see
# control_loop.c; e.g. --iterations 20, --co-runner). Its last line is one JSON
# object. `run.sh --cpp [ARGS]` runs plan_node instead (see plan_node.cpp).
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
  # The header alone as C++11, then the C++ example (C++17).
  echo '#include "hdvpd.h"
int main() { return hdvpd_abi_version() == HDVPD_ABI_VERSION ? 0 : 1; }' >"$out/abi.cpp"
  "${CXX:-c++}" -std=c++11 -Wall -Wextra -Werror -Iinclude "$out/abi.cpp" "$lib" -lpthread -ldl -lm \
    -o "$out/abi_cpp"
  "$out/abi_cpp"
  "${CXX:-c++}" -std=c++17 -O2 -Wall -Wextra -Werror -Iinclude examples/c/plan_node.cpp "$lib" \
    -lpthread -ldl -lm -o "$out/plan_node"
elif [ "${1:-}" = "--cpp" ]; then
  echo "run.sh --cpp: no C++ compiler (${CXX:-c++})" >&2
  exit 1
fi
if [ "${1:-}" = "--cpp" ]; then
  shift
  exec "$out/plan_node" "$@"
fi
"$out/control_loop" "$@"
