#!/usr/bin/env bash
# The README's jitter table: in-process ticks and two-process round trips over iceoryx2, idle
# and with the other core loaded. About 4 minutes (`-- --quick`: under one).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p runtime --bin rsu
cargo bench -q -p rsu-benches --bench jitter -- "$@"
