"""The ClassicVRML (.x3dv) and JSON (.x3dj) encodings: each reads back into the same scene (the X3D
XML written from it is the same bytes), they are spelled as their standards say, and X_ITE, an
independent reader of all three, loads each into the same scene graph as the XML."""

from __future__ import annotations

import json
import logging
import re
import subprocess
from pathlib import Path

import pytest

from hanim_tools import files
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.exchange.classic_writer import xml_to_classic
from hanim_tools.exchange.json_reader import json_to_xml
from hanim_tools.exchange.json_writer import xml_to_json
from hanim_tools.humanoid.rebase import rebase

from .browser import SITE_BASE, launch, open_site, playwright, serve_site, x_ite_site
from .helpers import ANDYLOW, CORPUS, FILES, NANCY, PROTOS

BIN = Path(__file__).resolve().parents[1] / ".venv" / "bin"


def _sources(tmp_path) -> list[Path]:
    proto = tmp_path / "protos.wrl"
    proto.write_text(PROTOS, encoding="utf-8")
    out = [ANDYLOW, proto]
    if NANCY.exists():
        out.append(NANCY)
    out += [CORPUS / n for n in FILES if (CORPUS / n).exists()]
    return out


def _xml(path: Path) -> bytes:
    return x3d.to_x3d(rebase(files.read_humanoid(path)), x3d.X3DOptions(title="out"))


def test_each_encoding_reads_back_into_the_same_scene(tmp_path):
    logging.disable(logging.WARNING)
    try:
        checked = 0
        for src in _sources(tmp_path):
            xml = _xml(src)
            for ext, convert in ((".x3dv", xml_to_classic), (".x3dj", xml_to_json)):
                p = tmp_path / f"{src.stem}{ext}"
                p.write_bytes(convert(xml))
                assert _xml(p) == xml, f"{src.name} through {ext}"
                checked += 1
        assert checked >= 6
    finally:
        logging.disable(logging.NOTSET)


def test_classic_encoding_is_spelled_as_iso_19776_2():
    text = xml_to_classic(_xml(ANDYLOW)).decode()
    lines = text.splitlines()
    assert lines[:3] == ["#X3D V4.0 utf8", "PROFILE Immersive", "COMPONENT HAnim:1"]
    assert 'META "generator" "hanim-tools"' in lines
    assert re.search(r"^DEF hanim_HumanoidRoot HAnimJoint \{$", text, re.M) is None  # it sits in skeleton [ ]
    assert re.search(r"^  skeleton \[\n    DEF hanim_HumanoidRoot HAnimJoint \{", text, re.M)
    assert re.search(r"^ROUTE MotionUpdater\.\w+_rotation_changed TO hanim_\w+\.set_rotation$", text, re.M)
    assert re.search(r'^  url \[ "\\n?ecmascript:', text, re.M) or 'url [ "ecmascript:' in text
    # SFString quoted, MFString bracketed, SFBool upper case.
    assert 'name "HumanoidRoot"' in text and re.search(r'info \[ "', text)


def test_json_encoding_is_spelled_as_iso_19776_5():
    doc = json.loads(xml_to_json(_xml(ANDYLOW)))
    x = doc["X3D"]
    assert x["encoding"] == "UTF-8" and x["@version"] == "4.0" and x["@profile"] == "Immersive"
    assert x["head"]["component"] == [{"@name": "HAnim", "@level": 1}]
    children = x["Scene"]["-children"]
    hum = next(c["HAnimHumanoid"] for c in children if "HAnimHumanoid" in c)
    root = hum["-skeleton"][0]["HAnimJoint"]
    assert root["@name"] == "HumanoidRoot" and isinstance(root["@translation"], list)
    assert all(isinstance(v, (int, float)) for v in root["@translation"])
    assert all("HAnimJoint" in j and set(j["HAnimJoint"]) == {"@USE"} for j in hum["-joints"])
    script = next(c["Script"] for c in children if "Script" in c)
    assert script["field"][0] == {"@accessType": "inputOnly", "@name": "set_pose", "@type": "MFRotation",
                                  "@appinfo": script["field"][0]["@appinfo"]}
    assert script["#sourceCode"][0] == "ecmascript:"
    routes = [c["ROUTE"] for c in children if "ROUTE" in c]
    assert routes and set(routes[0]) == {"@fromNode", "@fromField", "@toNode", "@toField"}


def test_json_reader_refuses_what_is_not_x3d_json():
    from hanim_tools.errors import X3DInputError

    with pytest.raises(X3DInputError, match=r"a\.x3dj:1:\d+: not valid JSON"):
        json_to_xml("{oops", "a.x3dj")
    with pytest.raises(X3DInputError, match="expected an X3D JSON document"):
        json_to_xml('{"Scene": []}', "a.x3dj")
    with pytest.raises(X3DInputError, match="must be an object with one key"):
        json_to_xml('{"X3D": {"Scene": {"-children": [{"Group": {}, "Box": {}}]}}}', "a.x3dj")


def test_hanim_rebase_writes_each_encoding_by_its_extension(tmp_path):
    for ext, head in ((".x3dv", b"#X3D V4.0 utf8\n"), (".x3dj", b'{\n "X3D": {')):
        out = tmp_path / f"Andy{ext}"
        r = subprocess.run([str(BIN / "hanim-rebase"), str(ANDYLOW), "-o", str(out), "-q"], capture_output=True)
        assert r.returncode == 0, r.stderr
        assert out.read_bytes().startswith(head)


_SIGNATURE_JS = """async (url) => {
  const browser = X3D.getBrowser(document.querySelector("x3d-canvas"));
  await browser.loadURL(new X3D.MFString(url));
  const scene = browser.currentScene, seen = new Set(), types = {};
  const SF = X3D.X3DConstants.SFNode, MF = X3D.X3DConstants.MFNode;
  const walk = (node) => {
    if (!node || seen.has(node)) return;
    seen.add(node);
    const t = node.getNodeTypeName();
    types[t] = (types[t] || 0) + 1;
    for (const fd of node.getFieldDefinitions()) {
      if (fd.accessType === X3D.X3DConstants.inputOnly || fd.accessType === X3D.X3DConstants.outputOnly) continue;
      const v = node[fd.name];
      if (fd.dataType === SF) walk(v);
      else if (fd.dataType === MF && v) for (let i = 0; i < v.length; ++i) walk(v[i]);
    }
  };
  for (const n of scene.rootNodes) walk(n);
  return {types, routes: scene.routes.length, protos: scene.protos.length,
          externprotos: scene.externprotos.length};
}"""


@pytest.mark.browser
def test_x_ite_loads_the_three_encodings_into_the_same_scene(tmp_path):
    site = x_ite_site(tmp_path / "site")
    logging.disable(logging.WARNING)
    try:
        names = []
        for src in [ANDYLOW, tmp_path / "protos.wrl"] + [CORPUS / n for n in ("Humanoid2.x3d", "gunner.wrl")]:
            if src.name == "protos.wrl":
                src.write_text(PROTOS, encoding="utf-8")
            if not src.exists():
                continue
            xml = _xml(src)
            for ext, data in ((".x3d", xml), (".x3dv", xml_to_classic(xml)), (".x3dj", xml_to_json(xml))):
                (site / f"{src.stem}{ext}").write_bytes(data)
            names.append(src.stem)
    finally:
        logging.disable(logging.NOTSET)
    base = SITE_BASE
    with playwright() as pw:
        browser = launch(pw)
        page = browser.new_page()
        serve_site(page, site)
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        missing: list[str] = []
        page.on("response", lambda r: missing.append(r.url) if r.status == 404 else None)
        page.set_default_timeout(30000)

        def signature(name: str) -> dict:
            # A fresh page for each file with an EXTERNPROTO: X_ITE remembers one it could not fetch.
            if name.startswith("protos") or not page.evaluate("!!window.X3D"):
                open_site(page)
            return page.evaluate(_SIGNATURE_JS, f"{base}/{name}")

        for stem in names:
            sigs = {ext: signature(stem + ext) for ext in (".x3d", ".x3dv", ".x3dj")}
            assert sigs[".x3d"]["types"].get("HAnimHumanoid") == 1, (stem, sigs[".x3d"])
            assert sigs[".x3dv"] == sigs[".x3d"], stem
            assert sigs[".x3dj"] == sigs[".x3d"], stem
            if stem == "protos":
                assert sigs[".x3d"]["protos"] == 1 and sigs[".x3d"]["externprotos"] == 1
                assert sigs[".x3d"]["types"]["Blinker"] == 2
        browser.close()
    # Only the EXTERNPROTO's own files (not shipped) and a corpus texture may fail to load.
    assert {m.rsplit("/", 1)[-1] for m in missing} <= {"far.wrl", "zBlueSpiralBkg2.gif"}, missing
    bad = [e for e in errors if not re.search(r"far\.wrl|example\.org|Failed to fetch|Not Found|File not found|"
                                              r"Failed to load resource|web3d\.org", e)]
    assert bad == []
