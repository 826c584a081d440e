"""The refusal type every check raises, the progress log, and file hashing."""

import hashlib
import sys

PROG = "import-fastwam"


class Refusal(Exception):
    """Bad input or a failed step: reported as one `import-fastwam: error: ...` line, exit code 1."""


def log(message):
    """One progress line on stderr (the real checkpoint takes minutes: a line per stage)."""
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)


def warn(message):
    print(f"{PROG}: warning: {message}", file=sys.stderr, flush=True)


def sha256_file(path, chunk=8 << 20):
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while True:
                block = f.read(chunk)
                if not block:
                    break
                h.update(block)
    except OSError as e:
        raise Refusal(f"{path}: cannot read: {e.strerror or e}") from None
    return h.hexdigest()


def human_bytes(n):
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.2f} {unit}"
    return f"{n} bytes"


def plural(n, word):
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def listed(items, limit=10):
    """A one-line list: the first `limit` items, then '... and N more'."""
    items = list(items)
    text = ", ".join(items[:limit])
    if len(items) > limit:
        text += f", ... and {len(items) - limit} more"
    return text
