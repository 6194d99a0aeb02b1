"""Makes a tool's Python dependencies available without installing anything by hand.

`ensure(packages, modules)`: if importing `modules` fails, create (once) the virtualenv
`target/bench-venv` in the repository, pip-install `packages` into it and re-run the calling
script with that interpreter. PyPI is the only network access it needs.
"""
import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VENV = os.path.join(REPO, "target", "bench-venv")


def ensure(packages, modules):
    try:
        for m in modules:
            __import__(m)
        return
    except ImportError:
        if os.environ.get("RPEOD_BENCH_VENV") == "1":
            raise
    py = os.path.join(VENV, "bin", "python")
    if not os.path.exists(py):
        print(f"creating {VENV} for {', '.join(packages)}", file=sys.stderr)
        subprocess.check_call([sys.executable, "-m", "venv", VENV])
    subprocess.check_call([py, "-m", "pip", "install", "-q", "--disable-pip-version-check", *packages])
    os.environ["RPEOD_BENCH_VENV"] = "1"
    os.execv(py, [py, *sys.argv])
