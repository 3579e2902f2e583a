"""Quickstart: BFR-CL on the shipped PointFusionHost, one generated frame, one training step (~10 s on one core).

    .venv/bin/python examples/quickstart.py

The README's quickstart is this file from the imports on; tests/test_quickstart.py runs it.
"""
import tempfile

import torch

import bfr
import bfr.corrupt
from bfr.sim.generate import generate_frame

torch.manual_seed(0); torch.set_num_threads(1)  # one thread: bit-reproducible CPU kernels

# A trained host shipped with the package, by name (`bfr models` lists them), and one frame of the synthetic
# KITTI-format world.
host = bfr.load_host("pointfusion")
frame = generate_frame(seed=7, k=0).frame
batch = host.preprocess([frame])

# BFR-C + BFR-L at the host's boundaries; the host is frozen and, untrained, the result is the host bit for bit.
repaired = bfr.attach(host, bfr.recipe_for_host(host, "cl"), check_identity=batch)
print(repaired.verify_identity(batch))  # identity certificate: ... bitwise equal to the host (torch.equal)
repaired.print_trainable_parameters()   # trainable params: 130,435 || all params: 621,812 || trainable%: 20.9766

# One training step on a fogged copy of the frame, through the host's own detection loss.
host0 = {k: v.clone() for k, v in host.state_dict().items()}  # every tensor before the step
repair0 = {k: v.clone() for k, v in repaired.repairs.state_dict().items()}
opt = torch.optim.AdamW([{"params": b.module.parameters(), "lr": b.lr} for b in repaired.branches])
foggy = host.preprocess([bfr.corrupt.apply(frame, "fog", severity=3, seed=0)])
repaired.train()
loss, terms = repaired.loss(foggy)      # any host method runs with the repair active
opt.zero_grad(); loss.backward(); opt.step()
repaired.eval()
host_same = all(torch.equal(v, host0[k]) for k, v in host.state_dict().items())
moved = sum(not torch.equal(v, repair0[k]) for k, v in repaired.repairs.state_dict().items())
print(f"loss {loss.item():.4f}; host tensors unchanged: {host_same}; repair tensors changed: {moved} of {len(repair0)}")

# Save the repair (weights, config, host fingerprint) and load it back onto the bare host.
with torch.no_grad():
    trained = repaired(foggy)["heatmap"]
with tempfile.TemporaryDirectory() as tmp:
    repaired.save_repair(tmp)              # repair.safetensors + repair.json
    host = repaired.detach()               # the bare host: hooks removed, flags and modes restored
    reloaded = bfr.load_repair(host, tmp)  # refuses a host whose fingerprint differs
    with torch.no_grad():
        same = torch.equal(reloaded(foggy)["heatmap"], trained)
print(f"reloaded repair reproduces the trained outputs: {same}")
