# Sourced by the setup scripts of virtual environments whose every pin is
# explicit (installed with --no-deps, so no resolver runs): the stamp, the
# venv and the install are the same for each, only the check differs.
#
#   pinned_venv NAME VENV REQUIREMENTS CALLER [--force] <<'PY'
#   ...a Python check that the installed set works...
#   PY
#
# Nothing is done when the stamp records the hash of REQUIREMENTS, CALLER,
# this file and the Python version; otherwise the venv is made if missing,
# the pins installed (binary wheels only) and the check run with the venv's
# Python, from standard input. Fails loudly when anything cannot be installed.
pinned_venv() {
    local name="$1" venv="$2" req="$3" caller="$4" force="${5:-}"
    local python="${PYTHON:-python3}"
    local stamp="$venv/.cylindtrack-$name.stamp"
    local hash
    hash="$(cat "$req" "$caller" "${BASH_SOURCE[0]}" | sha256sum | cut -d' ' -f1)"
    hash="$hash $("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"

    if [[ "$force" != "--force" && -f "$stamp" && "$(cat "$stamp")" == "$hash" && -x "$venv/bin/python" ]]; then
        echo "$(basename "$caller" .sh): $venv is up to date"
        return 0
    fi
    if [[ ! -x "$venv/bin/python" ]]; then
        echo "$(basename "$caller" .sh): creating $venv"
        "$python" -m venv "$venv"
    fi
    rm -f "$stamp"
    "$venv/bin/python" -m pip --disable-pip-version-check --no-input \
        install --no-deps --only-binary=:all: -r "$req"
    "$venv/bin/python" -
    echo "$hash" > "$stamp"
    echo "$(basename "$caller" .sh): done ($venv)"
}
