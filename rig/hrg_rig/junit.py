"""JUnit XML of a checklist (``hrg-run conformance --junit FILE``): one ``testcase`` per clause.

A clause that failed is a ``failure``; one that was not judged (not run, not reached, n/a, host too slow)
is ``skipped`` with its reason; the provenance block (:mod:`hrg_node.provenance`) becomes the suite's
``properties``.  The layout is the one of pytest's ``--junitxml`` (Jenkins, GitLab and GitHub read it).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

FAILED = "FAIL"
PASSED = ("pass",)


def write(path: str | Path, suite: str, cases: dict[str, dict[str, Any]], properties: dict[str, Any],
          wall_s: float) -> None:
    """Write the JUnit XML of a checklist, atomically (a temporary file renamed).

    :param path: the XML file
    :param suite: the suite's name (its classname, blanks as dots)
    :param cases: {name: {"result": ..., "detail": ..., "section": ...}} in order; result "FAIL" a failure,
        "pass" a pass, anything else skipped with its reason
    :param properties: the suite's properties (the provenance block)
    :param wall_s: the suite's time [s]
    """
    failures = sum(c["result"] == FAILED for c in cases.values())
    skipped = sum(c["result"] not in PASSED and c["result"] != FAILED for c in cases.values())
    root = ET.Element("testsuites")
    ts = ET.SubElement(root, "testsuite", name=suite, tests=str(len(cases)), failures=str(failures), errors="0",
                       skipped=str(skipped), time=f"{wall_s:.3f}")
    props = ET.SubElement(ts, "properties")
    for k, v in properties.items():
        ET.SubElement(props, "property", name=k, value="" if v is None else str(v))
    for name, c in cases.items():
        tc = ET.SubElement(ts, "testcase", classname=suite.replace(" ", "."), name=name, time="0")
        if c["result"] == FAILED:
            ET.SubElement(tc, "failure", message=c["detail"], type="nonconforming").text = c["detail"]
        elif c["result"] not in PASSED:
            ET.SubElement(tc, "skipped", message=f"{c['result']}: {c['detail']}")
        ET.SubElement(tc, "system-out").text = f"section {c['section']} of docs/firmware.md: {c['detail']}"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    ET.ElementTree(root).write(tmp, encoding="utf-8", xml_declaration=True)
    os.replace(tmp, path)
