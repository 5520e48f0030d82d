#!/usr/bin/env bash
# Create or refresh the repo's .venv (python3.11) and install tva_ros into it, editable.
# Idempotent: reinstalls only when requirements.txt, setup.py or setup.cfg changed since the
# last successful install (sha256 stamp in .venv/.tva-env-stamp). Run it or source it.
# TVA_ENV_FRESH=1 rebuilds the venv from scratch.

_tva_env() (
    set -euo pipefail
    root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
    venv="$root/.venv"
    stamp="$venv/.tva-env-stamp"
    want="$(cd "$root" && cat requirements.txt setup.py setup.cfg | sha256sum | cut -d' ' -f1)"
    mkdir -p "$venv"
    exec 9<"$venv"
    flock 9  # lock the directory itself: serialise concurrent runs (tests + demo together)
    if [[ "${TVA_ENV_FRESH:-0}" != 1 && -f "$stamp" && "$(cat "$stamp")" == "$want" ]] \
        && "$venv/bin/python" -c '' 2>/dev/null; then
        return 0
    fi
    echo "env.sh: installing tva_ros and its dependencies into $venv (first run or changed requirements:" \
         "about 1.5 min, quiet; errors are shown)" >&2
    rm -f "$stamp"
    if [[ "${TVA_ENV_FRESH:-0}" == 1 ]] || ! "$venv/bin/python" -c '' 2>/dev/null; then
        python3.11 -m venv --clear "$venv"  # empties the directory but keeps it (and the lock)
    fi
    pip=("$venv/bin/python" -m pip install -q --disable-pip-version-check --progress-bar off)
    # Drop pip's per-package notes about configured local index paths that do not exist.
    noise='^WARNING: Location .* is ignored: it is neither a file nor a directory\.$'
    # --no-compile: byte-compiling all of scipy/matplotlib costs ~30 s; imports compile lazily.
    "${pip[@]}" --no-compile -r "$root/requirements.txt" 2> >(grep -Ev "$noise" >&2)
    "${pip[@]}" -e "$root" 2> >(grep -Ev "$noise" >&2)
    # ... but only the packages a command imports, byte-compiled once here (about 8 s): with
    # PYTHONDONTWRITEBYTECODE set on these machines nothing is ever cached, and every `tva`
    # command would compile matplotlib, numpy, rosbags ... again (about 2.5 s of each `tva analyze`).
    # The ROS wheels ship .pyc files stamped with their build's source times, stale once pip has
    # installed the sources: without this, 107 modules (std_msgs, rclpy ...) compiled per `tva analyze`.
    site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
    compiled=("$site"/scipy/*.py)
    for pkg in matplotlib mpl_toolkits numpy scipy/_lib scipy/linalg rosbags PIL mcap mcap_ros2 \
               fatpack contourpy cycler dateutil kiwisolver pyparsing packaging yaml backports tqdm lark fontTools \
               lz4 ament_index_python rpyutils rosidl_pycommon typing_extensions.py ruamel \
               rclpy std_msgs sensor_msgs diagnostic_msgs builtin_interfaces rcl_interfaces rosgraph_msgs \
               rosidl_parser rosidl_generator_py zstandard em.py; do
        if [[ -e "$site/$pkg" ]]; then compiled+=("$site/$pkg"); fi
    done
    "$venv/bin/python" -m compileall -q -j 0 "${compiled[@]}" "$root/tva_ros" >/dev/null || true
    # setup.cfg puts the console scripts in lib/tva_ros (where ament/colcon and `ros2 run` want
    # them); link them into the venv's bin so that .venv/bin/tva works as well
    rm -f "$venv"/bin/{source,solver,monitor,recorder}   # generic names of older installs
    for script in "$venv"/lib/tva_ros/tva*; do   # tva and tva-<node>: no generic names on PATH
        [[ -e "$script" ]] && ln -sf "../lib/tva_ros/$(basename "$script")" "$venv/bin/$(basename "$script")"
    done
    echo "$want" >"$stamp"
)

if [[ "${BASH_SOURCE[0]}" == "$0" ]]; then
    _tva_env
else
    _tva_env || return
    TVA_VENV="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)/.venv"
    export TVA_VENV
fi
