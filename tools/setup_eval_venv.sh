#!/usr/bin/env bash
# Create the evaluation-reference venv (/work/main/.venv-eval, or $EVAL_VENV)
# for tools/trackeval_parity.py, idempotently (tools/pinned_venv.sh). Every
# pin is explicit, so trackeval's plotting/video dependencies stay out.
# Usage: tools/setup_eval_venv.sh [--force]
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
source "$here/pinned_venv.sh"

pinned_venv eval "${EVAL_VENV:-$root/.venv-eval}" "$here/requirements-eval.txt" "$here/setup_eval_venv.sh" "${1:-}" <<'PY'
import contextlib, importlib.util, os, sys
with contextlib.redirect_stdout(sys.stderr):
    import trackeval  # noqa: F401
    from trackeval.metrics import HOTA, CLEAR, Identity  # noqa: F401
spec = importlib.util.find_spec("motmetrics")
assert spec is not None, "motmetrics missing"
data = os.path.join(spec.submodule_search_locations[0], "data")
for seq in ("TUD-Campus", "TUD-Stadtmitte"):
    for name in ("gt.txt", "test.txt"):
        assert os.path.isfile(os.path.join(data, seq, name)), f"{seq}/{name} missing in {data}"
print("setup_eval_venv: trackeval", trackeval.__version__, "and the TUD data are importable")
PY
