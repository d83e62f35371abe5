"""``python -m epc.data.synthetic``: the renderer's frame rates at 128x416."""
from . import render

for ss in (2, 1):
    for stereo in (False, True):
        wall, cpu = render.benchmark(supersampling=ss, stereo=stereo)
        print(f"render_sequence 128x416, supersampling {ss}x{ss}, stereo {stereo}, {render.RENDER_THREADS} threads: "
              f"{wall:.1f} frames/s ({cpu:.1f} per CPU second)")
