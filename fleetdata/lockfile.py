"""The exact set of installed packages a build is reproducible with (``constraints.txt``).

:func:`closure` walks the installed distributions' requirements from ``fleetdata`` with its
``build``, ``s3``, ``test`` and ``torch`` extras (markers evaluated for this interpreter) and returns
every package it reaches with its installed version; ``python -m fleetdata.lockfile FILE``
(``make lock``) writes them as pins under the file's comment header.
"""

from __future__ import annotations

import sys
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

EXTRAS = frozenset({"build", "s3", "test", "torch"})


def closure(root: str = "fleetdata", extras: frozenset[str] = EXTRAS) -> dict[str, str]:
    """Installed name -> version (local labels such as ``+cpu`` dropped) of everything ``root``
    with ``extras`` requires, transitively; ``root`` itself is left out."""
    dists = {canonicalize_name(d.metadata["Name"]): d for d in metadata.distributions()}
    found: dict[str, str] = {}
    todo, seen = [(root, extras)], set()
    while todo:
        name, wanted = todo.pop()
        key = canonicalize_name(name)
        if (key, wanted) in seen:
            continue
        seen.add((key, wanted))
        dist = dists.get(key)
        if dist is None:
            raise LookupError(f"{name} is required but not installed; install '.[test]' first")
        if key != canonicalize_name(root):
            found[dist.metadata["Name"]] = dist.version.split("+", 1)[0]
        for text in dist.requires or ():
            req = Requirement(text)
            envs = [{"extra": e} for e in (wanted or {""})]
            if req.marker is None or any(req.marker.evaluate(env) for env in envs):
                todo.append((req.name, frozenset(req.extras)))
    return dict(sorted(found.items(), key=lambda kv: canonicalize_name(kv[0])))


def pins(path: Path) -> dict[str, str]:
    """The ``name==version`` lines of a constraints file, by canonical name."""
    out: dict[str, str] = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            req = Requirement(line)
            (spec,) = req.specifier
            out[canonicalize_name(req.name)] = spec.version
    return out


def main(argv: list[str]) -> int:
    (target,) = argv
    path = Path(target)
    header = [line for line in path.read_text().splitlines() if line.startswith("#")] if path.exists() else []
    body = [f"{name}=={version}" for name, version in closure().items()]
    path.write_text("\n".join([*header, *body]) + "\n")
    print(f"{path}: {len(body)} packages")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
