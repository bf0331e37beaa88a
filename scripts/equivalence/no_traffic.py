#!/usr/bin/env python3
"""Build WORK/configs_notraffic/ : a copy of THEIR_CHECKOUT/configs/ in which every
vehicle-producing element (<flow>, <trip>, <vehicle>, <person>, <route>-less ...) whose id is
not one of the convoy vehicles veh1..veh8 is cut out of convoy_*.rou_scene.xml.
Everything else (vTypes, vTypeDistribution, sumocfg, net files) is copied byte-for-byte.

Also builds the cwd shim WORK/cwd_notraffic/ whose `configs` is a symlink to
configs_notraffic, because MutilEnv hard-codes the relative path configs/convoy_{task}.sumocfg
in both __init__ (traci.start) and reset (traci.load).
"""
import argparse
import os
import re
import shutil
import xml.etree.ElementTree as ET

ap = argparse.ArgumentParser()
ap.add_argument("--ref", required=True, help="a checkout of github.com/chuduanfeng/ConvoyLLM")
ap.add_argument("--work", required=True)
a = ap.parse_args()
SRC = os.path.join(os.path.abspath(a.ref), "configs")
DST = os.path.join(os.path.abspath(a.work), "configs_notraffic")
SHIM = os.path.join(os.path.abspath(a.work), "cwd_notraffic")
CONVOY = {f"veh{i}" for i in range(1, 9)}
VEH_TAGS = ("flow", "trip", "vehicle", "person", "personFlow", "container", "containerFlow")

os.makedirs(DST, exist_ok=True)
for name in sorted(os.listdir(SRC)):
    src = os.path.join(SRC, name)
    dst = os.path.join(DST, name)
    if not name.endswith(".rou_scene.xml"):
        shutil.copyfile(src, dst)
        continue
    text = open(src, encoding="utf-8").read()
    root = ET.fromstring(text.encode("utf-8"))
    removed = []
    for el in root.iter():
        if el.tag in VEH_TAGS and el.get("id") not in CONVOY:
            removed.append((el.tag, el.get("id")))
    new = text
    for tag, vid in removed:
        # self-closing element or element with a body, located by its id attribute
        pat = re.compile(r'[ \t]*<%s\b[^>]*\bid="%s"[^>]*?(/>|>.*?</%s>)[ \t]*\r?\n?'
                         % (tag, re.escape(vid), tag), re.S)
        new, n = pat.subn("", new, count=1)
        assert n == 1, (name, tag, vid)
    # sanity: the remaining vehicles are exactly the convoy
    left = [(e.tag, e.get("id")) for e in ET.fromstring(new.encode("utf-8")).iter() if e.tag in VEH_TAGS]
    assert {v for _, v in left} <= CONVOY, left
    open(dst, "w", encoding="utf-8").write(new)
    print(f"{name}: removed {removed or 'nothing'}; kept {[v for _, v in left]}")

os.makedirs(SHIM, exist_ok=True)
link = os.path.join(SHIM, "configs")
if not os.path.islink(link):
    os.symlink(DST, link)
print("shim:", link, "->", os.readlink(link))
