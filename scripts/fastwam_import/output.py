"""Atomic output: everything is written into a temporary sibling of -o (same parent, so the final rename stays
on one file system) and renamed into place only when complete and validated. On any error, Ctrl-C or SIGTERM
the temporary is removed and nothing partial is left; an existing -o is refused unless --force, and even then
it is replaced only once the new output is complete. (SIGKILL cannot be caught: it may leave the hidden
temporary `.NAME.import-fastwam-*` beside -o, never a partial -o.)
"""

import os
import shutil
import signal
import tempfile

from .common import Refusal, human_bytes

TMP_TAG = ".import-fastwam-"


class Interrupted(BaseException):
    """SIGTERM / SIGHUP, raised like KeyboardInterrupt so that the cleanup runs."""


def install_signal_handlers():
    def handler(signum, frame):
        raise Interrupted(signal.Signals(signum).name)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)


def _same_or_inside(path, directory):
    path, directory = os.path.realpath(path), os.path.realpath(directory)
    return path == directory or path.startswith(directory.rstrip(os.sep) + os.sep)


def check_target(target, force, inputs, kind):
    """Refuses an -o that is, or (as a directory) holds, an input; an existing -o without --force; an existing
    -o of the wrong kind ("directory" or "file"); a missing parent directory."""
    for path in inputs:
        if path is not None and os.path.exists(target) and _same_or_inside(path, target):
            raise Refusal(f"-o {target}: is {'' if kind == 'file' else 'or holds '}the input {path}; refusing to "
                          f"overwrite an input")
    parent = os.path.dirname(os.path.abspath(target))
    if not os.path.isdir(parent):
        raise Refusal(f"-o {target}: the parent directory {parent} does not exist")
    if os.path.lexists(target):
        if not force:
            raise Refusal(f"-o {target}: already exists (pass --force to replace it once the new "
                          f"{'export' if kind == 'directory' else 'file'} is complete)")
        is_dir = os.path.isdir(target) and not os.path.islink(target)
        if kind == "directory" and not is_dir:
            raise Refusal(f"-o {target}: exists and is not a directory; not replacing it with an export")
        if kind == "file" and (is_dir or not os.path.isfile(target)):
            raise Refusal(f"-o {target}: exists and is not a regular file; not replacing it")


def check_space(target, needed):
    parent = os.path.dirname(os.path.abspath(target))
    free = shutil.disk_usage(parent).free
    if free < needed:
        raise Refusal(f"-o {target}: needs about {human_bytes(needed)} in {parent}, only {human_bytes(free)} free")


class Staging:
    """A temporary directory (kind "directory") or file path (kind "file") beside `target`."""

    def __init__(self, target, kind):
        self.target = target
        self.kind = kind
        parent = os.path.dirname(os.path.abspath(target))
        base = os.path.basename(os.path.normpath(target))
        try:
            if kind == "directory":
                self.path = tempfile.mkdtemp(prefix=f".{base}{TMP_TAG}", dir=parent)
                os.chmod(self.path, 0o777 & ~_umask())  # mkdtemp makes it 0700; the export is a normal directory
            else:
                # Keep the extension: `wam inspect` reads a .safetensors file by its content, but users see it.
                fd, self.path = tempfile.mkstemp(prefix=f".{base}{TMP_TAG}", suffix=".safetensors", dir=parent)
                os.close(fd)
                os.unlink(self.path)  # the writer creates it exclusively
        except OSError as e:
            raise Refusal(f"-o {target}: cannot create a temporary beside it in {parent}: {e.strerror or e}") from None
        self.committed = False

    def commit(self):
        """Renames the temporary into place; an old target (--force) is moved aside first and removed after."""
        target = self.target
        try:
            if self.kind == "file":
                os.replace(self.path, target)  # atomic for a file, old or not
            else:
                old = None
                if os.path.lexists(target):
                    old = tempfile.mkdtemp(prefix=f".{os.path.basename(os.path.normpath(target))}{TMP_TAG}old-",
                                           dir=os.path.dirname(os.path.abspath(target)))
                    old = os.path.join(old, "previous")
                    os.rename(target, old)
                try:
                    os.rename(self.path, target)
                except OSError:
                    if old is not None:
                        os.rename(old, target)  # put the previous export back
                        shutil.rmtree(os.path.dirname(old), ignore_errors=True)
                    raise
                if old is not None:
                    if os.path.islink(old):
                        os.unlink(old)
                    shutil.rmtree(os.path.dirname(old), ignore_errors=True)
        except OSError as e:
            raise Refusal(f"-o {target}: cannot move the result into place: {e.strerror or e}") from None
        self.committed = True
        fsync_dir(os.path.dirname(os.path.abspath(target)))

    def discard(self):
        if self.committed:
            return
        if self.kind == "directory":
            shutil.rmtree(self.path, ignore_errors=True)
        elif os.path.lexists(self.path):
            try:
                os.unlink(self.path)
            except OSError:
                pass


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def fsync_dir(path):
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
