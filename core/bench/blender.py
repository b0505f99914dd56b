"""Section 6: the Blender add-on's streaming, timed as its UI runs it (the bpy module,
no display): time to the first volume in the scene, each level's time split into fetch,
reconstruct, export, staging and the swap into the scene, and the longest timer call
(the UI's slice) per target and per kind of work. Each run is a fresh child process
running ``blender_addon/bench.py`` (core/ never imports bpy)."""

from __future__ import annotations

import importlib.util
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from haarvol.bench.machine import child_figures
from haarvol.bench.report import NOT_INSTALLED, Context, Section, Table, save_plot

__all__ = ["run"]

REPO = Path(__file__).resolve().parents[2]   # blender_addon/ sits beside core/ in the source tree


def run_child(store: Path, target: str, render_size: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="haarvol-bench-blender-") as cache:
        path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
        env = dict(os.environ, BLENDER_USER_RESOURCES=os.path.join(cache, "user"), PYTHONPATH=path)
        return child_figures([sys.executable, "-m", "blender_addon.bench", str(store), target, cache,
                              str(render_size)], "Blender", env)


def run(ctx: Context) -> Section:
    section = Section("6. Blender")
    if importlib.util.find_spec("bpy") is None:
        section.text(f"Not measured: bpy {NOT_INSTALLED} (`pip install 'haarvol[blender]'`).", "")
        return section
    if not (REPO / "blender_addon" / "bench.py").is_file():
        section.text(f"Not measured: the add-on's source ({REPO / 'blender_addon'}) is not beside this haarvol.", "")
        return section
    section.text(
        "The add-on in a fresh bpy process per run (Blender as a Python module, no display, factory settings): "
        "*Load Preview* then *Refine to Target* one level at a time down to level 0, all with `mode='TIMER'`, the"
        " add-on's `bpy.app.timers` callback called back to back as Blender's event loop would. *In the scene "
        "at*: seconds from calling Load Preview until the level was in the scene. Per level: *fetch* and "
        "*reconstruct* are `Refinement.step()` calls that read chunks or ran an inverse cycle, *export* the .vdb "
        "writes (volume target: in the add-on's writer process, openvdb holding the GIL there) or texture packing"
        " (plane stacks, a worker thread), *stage* the main-thread units that build the level's Blender data off "
        "to the side (a plane page's image made, then filled, at most 1024² pixels each; a volume's datablock), "
        "*swap* the one timer call that puts the staged level in the scene. The longest timer slice is how long "
        "the UI could not respond; the last table gives it per kind of call (*refine*: refinement steps and polls"
        " of a write). *Render s*: a Cycles render of that level once it is in the scene, with the headless "
        "defaults (the time spent rendering is left out of *in the scene at*). Level files go to a fresh cache "
        "folder per run; the plane target keeps to the add-on's default memory budget.",
        "")
    plot: dict[str, dict[str, Any]] = {}
    kinds = ("refine", "export", "stage", "swap")
    longest = Table(["volume, target", "longest slice ms", *(f"{k} ms" for k in kinds), ".vdb writer",
                     "render of level 0 s", "bpy"])
    render_size = 32 if ctx.quick else 512   # the headless default; quick: a thumbnail
    for volume in ctx.volumes:
        store = ctx.store(volume)
        for target in ("VOLUME", "PLANES"):
            ctx.log(f"[6] {volume.name} {target}")
            r = run_child(store, target, render_size)
            label = f"L{r['preview_level']} (preview)"
            table = Table(["level", "in the scene at s", "MB fetched", "fetch ms", "reconstruct ms", "export ms",
                           "stage ms", "swap ms", "render s"])
            renders = r["render"]["seconds"]
            for level, t in sorted(r["levels"].items(), key=lambda kv: -int(kv[0])):
                name = label if int(level) == r["preview_level"] else f"L{level}"
                table.add(name, t["in_scene"], t["bytes"] / 1e6, t["fetch"] * 1e3, t["reconstruct"] * 1e3,
                          t["export"] * 1e3, t["stage"] * 1e3, t["load"] * 1e3, renders.get(level, "-"))
            table.ratio("in the scene at s", label)
            note = (f"First volume in the scene after **{r['preview'] * 1e3:.0f} ms**; finest level reached: "
                    f"{r['final_level']}; longest timer slice {r['longest_slice'] * 1e3:.0f} ms; bpy {r['bpy']}."
                    + (f" Budget: {r['warning']}." if r["warning"] else ""))
            section.table(f"{volume.name}, {target.lower()} target", table, note)
            plot[f"{volume.name.split(' (')[0]}, {target.lower()}"] = r
            by_kind = r["slice_kinds"]
            longest.add(f"{volume.name}, {target.lower()}", r["longest_slice"] * 1e3,
                        *(by_kind[k] * 1e3 if k in by_kind else "-" for k in kinds),
                        r["writer"] if target == "VOLUME" else "-", renders.get("0", "-"), r["bpy"])
    section.table("Longest UI slice (one timer call) per target and kind of call", longest,
                  "The add-on's budget is about 50 ms a call: staging is bounded by the page size, the swap "
                  "moves pointers only, and a .vdb write runs in another process. On a shared machine a call "
                  "also waits for a core: compare with the same table on an idle one. *Render*: Cycles on the "
                  f"CPU with the headless defaults (`blender_addon.headless.setup_render`: {render_size} px, "
                  "8 samples for a volume object and 4 for plane stacks, the classic ray-marched volumes), of "
                  "level 0, camera framed on the volume as "
                  "`samples/stream_to_blend.py` does; each level's render is in its target's table.")

    def draw(axes: list[Any]) -> None:
        ax = axes[0]
        names, bottoms = [], []
        x = 0
        for case, r in plot.items():
            for level, t in sorted(r["levels"].items(), key=lambda kv: -int(kv[0])):
                bottom = 0.0
                for part, colour in zip(("fetch", "reconstruct", "export", "stage", "load"),
                                        ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:red")):
                    ax.bar(x, t[part] * 1e3, 0.8, bottom=bottom, color=colour, label=part if x == 0 else None)
                    bottom += t[part] * 1e3
                names.append(f"{case}\nL{level}")
                bottoms.append(bottom)
                x += 1
            x += 1
            names.append("")
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, fontsize=5, rotation=90)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylabel("ms per level")
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize=7)

    save_plot(ctx, section, "bench-blender.png", draw, panels=1,
              title="Blender: each level's time, fetch / reconstruct / export / stage / swap")
    return section

