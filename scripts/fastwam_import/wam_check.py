"""Finding `wam` and validating a result with `wam inspect` (the engine's own import: every file, field and
tensor). Order: --wam PATH, then the environment variable WAM, then build/tools/wam in this repository, then PATH.
"""

import os
import shutil
import subprocess

from .common import Refusal

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _executable(path):
    return os.path.isfile(path) and os.access(path, os.X_OK)


def find_wam(explicit):
    """-> (path or None, where it came from or what was searched)."""
    if explicit:
        if not _executable(explicit):
            raise Refusal(f"--wam {explicit}: not an executable file")
        return explicit, "--wam"
    env = os.environ.get("WAM")
    if env:
        if not _executable(env):
            raise Refusal(f"WAM={env}: not an executable file")
        return env, "WAM"
    built = os.path.join(REPO_ROOT, "build", "tools", "wam")
    if _executable(built):
        return built, "build/tools/wam"
    found = shutil.which("wam")
    if found:
        return found, "PATH"
    return None, f"--wam, $WAM, {built} and PATH"


def inspect(wam, path, shown_as):
    """Runs `wam inspect path`; returns its stdout with `path` replaced by `shown_as` (the result is inspected
    before it is renamed into place). Refuses if wam does."""
    try:
        r = subprocess.run([wam, "inspect", path], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    except OSError as e:
        raise Refusal(f"{wam}: cannot run: {e.strerror or e}") from None
    if r.returncode != 0:
        lines = [l for l in r.stderr.replace(path, shown_as).splitlines() if l.strip()]
        message = " | ".join(lines) if lines else f"exit code {r.returncode}"
        raise Refusal(f"wam inspect refused the converted result, so nothing was written: {message}")
    return r.stdout.replace(path, shown_as)
