"""The pass/fail count of the end-to-end scripts (release_end_to_end_test.py, vae_end_to_end_test.py): one line per
check, `ok` or `FAIL`, and `info` lines that are not checks."""


class Tally:
    def __init__(self):
        self.passed, self.failed = 0, 0

    def check(self, ok, line):
        print(("ok    " if ok else "FAIL  ") + line, flush=True)
        if ok:
            self.passed += 1
        else:
            self.failed += 1
        return ok

    @staticmethod
    def info(line):
        print("info  " + line, flush=True)
