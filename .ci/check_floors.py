"""Check that .ci/minimum-requirements.txt pins every dependency of pyproject.toml at its floor.

The minimum-version CI step installs those pins and runs a smoke subset of the tests; this check keeps the
pins and the floors the same numbers, so the floors users see are the versions that were tested.
"""

import pathlib
import re
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _floors() -> dict[str, str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = project["dependencies"] + project["optional-dependencies"]["test"]
    floors = {}
    for requirement in requirements:
        match = re.match(r"^([A-Za-z0-9_.-]+)\s*(?:\[[^]]*\])?\s*(.*)$", requirement)
        name, spec = match.group(1).lower(), match.group(2)
        floor = re.search(r">=\s*([0-9][^,\s]*)", spec)
        if floor is None:
            raise SystemExit(f"pyproject.toml: {requirement!r} has no floor (>=)")
        floors[name] = floor.group(1)
    return floors


def _pins() -> dict[str, str]:
    pins = {}
    path = ROOT / ".ci" / "minimum-requirements.txt"
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        match = re.fullmatch(r"([A-Za-z0-9_.-]+)==([0-9][^\s]*)", line)
        if match is None:
            raise SystemExit(f"{path}, line {number}: expected NAME==VERSION, got {line!r}")
        pins[match.group(1).lower()] = match.group(2)
    return pins


def _same(floor: str, pin: str) -> bool:
    # 1.26 and 1.26.0 name the same floor.
    pad = lambda v: tuple(int(p) for p in v.split(".")) + (0,) * (4 - len(v.split(".")))
    return pad(floor) == pad(pin)


def main() -> int:
    floors, pins = _floors(), _pins()
    # ruff is a lint tool, not a runtime dependency: the smoke subset does not need it at its floor.
    problems = [
        f"{name}: pyproject floor {floor}, pinned {pins.get(name, 'nothing')}"
        for name, floor in floors.items()
        if name != "ruff" and not (name in pins and _same(floor, pins[name]))
    ]
    for problem in problems:
        print(f"check_floors: {problem}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
