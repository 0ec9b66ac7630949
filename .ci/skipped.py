"""Print the node ids of the tests a pytest run skipped for a reason matching PATTERN (from its JUnit XML).

    python .ci/skipped.py JUNIT.xml [PATTERN]     # PATTERN: a regular expression, default 'jax' (any case)

CI's first pass is the README's (no JAX installed); its second pass runs exactly the cases this prints, once JAX is
installed: every JAX case runs once, and none is missed by a name filter. A module skipped whole prints its file.
"""

from __future__ import annotations

import re
import sys
import xml.etree.ElementTree as ET


def skipped(junit: str, pattern: str = "jax") -> list[str]:
    """Node ids (``tests/test_x.py::test_y[p]``, or ``tests/test_x.py`` for a whole module) skipped for ``pattern``."""
    wanted = re.compile(pattern, re.IGNORECASE)
    ids = []
    for case in ET.parse(junit).iter("testcase"):
        skip = case.find("skipped")
        if skip is None or not wanted.search(f"{skip.get('message', '')} {skip.text or ''}"):
            continue
        module, name = case.get("classname", ""), case.get("name", "")
        if not module:  # the whole module was skipped at collection: name is its dotted path
            ids.append(name.replace(".", "/") + ".py")
        else:  # classname is the dotted module (plus a class, if any)
            parts = module.split(".")
            path = "/".join(p for p in parts if not p[:1].isupper()) + ".py"
            klass = [p for p in parts if p[:1].isupper()]
            ids.append("::".join([path, *klass, name]))
    return ids


if __name__ == "__main__":
    found = skipped(*sys.argv[1:3])
    if not found:
        sys.exit(f"no test of {sys.argv[1]} was skipped for {sys.argv[2:3] or ['jax']}")
    print("\n".join(found))
