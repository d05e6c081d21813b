"""The benchmarks and evaluation harnesses of ivm, each run as ``ivm bench NAME`` (``ivm bench --help``).

- ``memory``: the memory's speed against the plain equations (``ivm bench memory``)
- ``pipeline``: the services under load (``ivm bench pipeline``)
- ``wire``: bytes on a camera board's link, float16's effect on the scores (``ivm bench wire``)
- ``recall``: memorability, interest that fades and returns (``ivm bench recall``)
- ``paste``: a real object pasted into a real clip, localised (``ivm bench paste BASE``)
- ``ucsd``: frame-level ROC AUC on a UCSD-layout dataset (``ivm bench ucsd ROOT``)
- ``merge``: a peer's memory merged, from Python only (``ivm.bench.merge.merge_figures``)

Results and the settings they were measured with are in bench/README.md.
"""

# ``ivm bench stages``' timed frames: the whole bundled clip, as a mission meets new scenes (its first 40 hold one
# cut, and a full memory's step read 28.6 ms over them against 36.3 over the clip, bench/README.md); here, not in
# ``stages``, so that the command line's parser reads it without importing torch
STAGE_FRAMES = 249
