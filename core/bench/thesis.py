"""The seed thesis' timing tables (Tables 5.1-5.6), quoted for context beside the
rendering section: SGI workstations, Java3D against OpenGL/C++, one Haar iteration."""

from __future__ import annotations

__all__ = ["TABLES", "thesis_tables"]

# (number, title, rows): each row "slices/planes", then loading, processing, rendering and
# total ms, each Java then C++, exactly as printed in the thesis
TABLES: list[tuple[str, str, list[str]]] = [
    ("5.1", "Timing of a cancer cell rendering on Machine1", [
        "8/16 10560.6 4.2 5252 6791.1 156 .005 15968.6 6795.3",
        "16/32 10458.3 4.6 8360 13903.5 163.3 .005 18981.6 13908.1",
        "32/64 10268 4.6 17708 28952.9 166.33 .005 28142.33 28957.5",
        "64/128 10179.3 4.6 38370.6 61081.3 188 .005 48737.9 61085.9",
        "128/256 9926.3 4.5 96933.6 120153.7 229 .005 107088.9 120158.2",
        "256/512 10344.6 4.9 276297 241724.8 304.3 .006 286945.9 241729.7"]),
    ("5.2", "Timings of a cancer cell rendering on Machine2", [
        "8/16 10153 4.8 5849 8256.9 150.3 .005 16152.3 8261.7",
        "16/32 10137.6 4.5 9264.6 14528.3 157 .004 19559.2 14532.8",
        "32/64 10128 4.5 17898.3 27949.7 165 .004 28191.3 27954.2",
        "64/128 10215 4.6 40122 58282.2 183.6 .004 50520.6 58286.8",
        "128/256 10188.3 4.5 104429 122234.3 224.33 .004 114841.6 122243.3",
        "256/512 10101 4.6 298917.6 221770 304 .004 309322.6 221774.6"]),
    ("5.3", "Timings of a MRI brain rendering on Machine1", [
        "8/16 2918 331.7 3172 452.9 151.6 .006 6241.6 784.6",
        "16/32 2929.3 319.0 4817.3 877.9 151.6 .004 7898.2 1196.9",
        "32/64 2800.3 325.6 8367.6 2175.1 167 .005 7769.2 2500.7",
        "64/128 2923.3 336.8 16363 4818.0 187.6 .004 19473.9 5154.8",
        "128/256 2880 344.4 37358 11095.3 224.3 .005 40462.3 11439.7"]),
    ("5.4", "Timings of a MRI brain rendering on Machine2", [
        "8/16 2918 331.7 3172 452.9 151.6 .006 6241.6 784.6",
        "16/32 2929.3 319.0 4817.3 877.9 151.6 .004 7898.2 1196.9",
        "32/64 2800.3 325.6 8367.6 2175.1 167 .005 7769.2 2500.7",
        "64/128 2923.3 336.8 16363 4818.0 187.6 .004 19473.9 5154.8",
        "128/256 2880 344.4 37358 11095.3 224.3 .005 40462.3 11439.7"]),
    ("5.5", "Timings of a CT skull rendering on Machine1", [
        "8/16 1815.6 4.4 14460.3 9958.9 151.6 .005 16427.5 9963.3",
        "16/32 1857.3 4.8 34466.3 21316.0 157.3 .006 336480.9 21321.8",
        "32/64 1857.6 4.8 94608.3 46291.5 168.6 .005 96634.5 46296.3",
        "64/128 1861.6 4.8 275829.3 95996.1 185.6 .005 277876.5 96000.9",
        "128/256 2180 4.9 848489 201215.9 215 .005 850884 201220.8"]),
    ("5.6", "Timings of a CT skull rendering on Machine2", [
        "8/16 1609.6 4.8 16093 9687.7 153.3 .004 17855.9 9692.5",
        "16/32 1565.33 4.8 37753 19241.9 157 .004 39475.3 19246.7",
        "32/64 1532.33 4.8 101831 41092.1 165.6 .006 103528.9 41096.9",
        "64/128 1528 4.9 296632 84611.7 186.6 .005 298346.6 84616.6",
        "128/256 1525 4.9 951055 177003.8 234 .005 952814 177008.7"]),
]


def thesis_tables() -> list[str]:
    """The tables as markdown, with what they measured and what to make of them here."""
    lines = [
        "### The thesis' timings, for context (seed, Tables 5.1-5.6)",
        "",
        "Quoted as printed. Machine1: SGI, four 400 MHz IP27, 4096 MB, InfiniteReality3; Machine2: SGI Octane, "
        "two 400 MHz IP30, 1024 MB, V8 graphics. Loading = data into the mesh structure; processing = the Haar "
        "transform (one iteration) and the texture buffer (for Java3D also the planes); rendering = drawing "
        "the texture planes; each an average of three runs. The thesis prints Table 5.4 identical to 5.3, "
        "and Table 5.5's Java total for 16/32 (336480.9) is not the sum of its parts (about 36481). "
        "Their *rendering* column times issuing the draw (C++: microseconds, before the GPU has drawn "
        "anything); the ms / frame above include `glFinish`, so they are the whole frame.",
        "",
    ]
    header = ("| slices/planes | loading Java | loading C++ | processing Java | processing C++ | rendering Java "
              "| rendering C++ | total Java | total C++ |")
    for number, title, rows in TABLES:
        lines += [f"**Table {number}: {title}** (ms)", "", header, "|---" + "|--:" * 8 + "|"]
        lines += ["| " + " | ".join(row.split()) + " |" for row in rows]
        lines.append("")
    return lines
