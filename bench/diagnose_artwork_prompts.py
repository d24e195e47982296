"""Does a segmenter read label artwork from a prompt? On held-out pretraining scenes
(runs/pretrain-v2/cache, the second generation's scene cache), for one instance that wears
artwork per scene: presence of "<its artwork> <colour> <category>", of the same with artwork
no instance there wears, and of the plain "<colour> <category>".

    .venv/bin/python bench/diagnose_artwork_prompts.py runs/pretrain-v3/best [more checkpoints]

(docs/pretrain/second-generation.md, "Why the artwork AUC stays at chance")
"""

import sys, numpy as np, torch
from pathlib import Path
from fomtool.seg import pretrain as P
from fomtool.seg.sam3 import Segmenter
torch.set_num_threads(1)
r = P.Recipe()
shards = sorted(Path("runs/pretrain-v2/cache").glob("eval_*.npz"))  # the recipe's eval worlds
data = P.SceneSet.load(shards)
P.attach_patterns(data, r.eval_worlds, r.eval_scenes_per_world)
for ck in sys.argv[1:]:  # one line per checkpoint
    seg = Segmenter.load(ck, device="cpu"); seg.model.eval()
    rng = np.random.default_rng(0); rows = []
    with torch.no_grad():
        for i in range(80):
            inst = data.instances[i]; worn = [o for o in inst if o.get("pattern")]
            if not worn: continue
            o = worn[int(rng.integers(len(worn)))]; cc = f"{o['colour']} {o['category']}"
            others = [w for w in P.ARTWORK if not P.matching(inst, f"{w} {cc}")]
            if not others: continue
            phrases = [f"{o['pattern']} {cc}", f"{rng.choice(others)} {cc}", cc]
            tok, val = seg.concept_tokens(phrases)
            vis = seg.vision(seg.preprocess([data.images[i]])).select([0, 0, 0])
            rows.append(seg.forward(vis, tok, val).presence.tolist())
    a = np.array(rows)
    print(ck, len(a), "presence worn / other / plain: %.3f %.3f %.3f" % tuple(a.mean(0)),
          "| mean |worn-plain| %.4f, mean |worn-other| %.4f, worn>other %.2f" % (np.abs(a[:,0]-a[:,2]).mean(), np.abs(a[:,0]-a[:,1]).mean(), (a[:,0]>a[:,1]).mean()))
