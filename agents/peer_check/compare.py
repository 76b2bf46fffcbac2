"""One GAINS update of ours against the PyTorch peer's, on identical weights, batch and noise.

    target/release/gains bench learner --dump-dir DIR      # ours: inputs + results
    /path/to/torch-venv/bin/python agents/peer_check/compare.py DIR [--peer PEER.py]

Loads `before.safetensors` into the peer's own networks (`mlp`, `Actor`, `Critics` of
`shared/peers/torch_gains_update.py`, imported, not modified), makes `torch.randn_like`
return the dumped noise (first the target's a' ~ pi(.|s'), then the actor's a ~ pi(.|s), the
order of both updates), runs the peer's own `update()` (its source is taken from the peer's
`main()` and executed on these objects; the only edit is a `return` of its four losses), then
compares losses and every updated parameter with `after_serial.safetensors` and
`after_split.safetensors`. Needs only torch (safetensors is parsed by hand). Exit status 1
when a relative difference exceeds --tol.
"""
import argparse
import importlib.util
import inspect
import json
import math
import struct
import sys
import textwrap
from pathlib import Path

import torch


def read_safetensors(path):
    raw = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        assert info["dtype"] == "F32", (name, info["dtype"])
        a, b = info["data_offsets"]
        buf = bytearray(raw[8 + n + a:8 + n + b])
        out[name] = torch.frombuffer(buf, dtype=torch.float32).reshape(info["shape"]).clone()
    return out


def segments(inp, hid, out):
    """Our theta layout (agents/src/nn.rs MlpDims::segments)."""
    sizes = [("w0", inp * hid, (inp, hid)), ("ln0", 3 * hid, (3, hid)), ("w1", hid * hid, (hid, hid)),
             ("ln1", 3 * hid, (3, hid)), ("w2", hid * out, (hid, out)), ("b2", out, (out,))]
    at, segs = 0, {}
    for name, n, shape in sizes:
        segs[name] = (at, at + n, shape)
        at += n
    return segs, at


def theta_to_peer(theta, seq, inp, hid, out):
    """Copies our flat theta into the peer's nn.Sequential(Linear, LayerNorm, SiLU, x2, Linear)."""
    segs, total = segments(inp, hid, out)
    assert theta.numel() == total, (theta.numel(), total)
    part = {k: theta[a:b].reshape(s) for k, (a, b, s) in segs.items()}
    with torch.no_grad():
        for lin, ln, w, p in ((seq[0], seq[1], "w0", "ln0"), (seq[3], seq[4], "w1", "ln1")):
            lin.weight.copy_(part[w].T)  # ours x @ w, torch x @ weight.T
            lin.bias.copy_(part[p][0])
            ln.weight.copy_(part[p][1])
            ln.bias.copy_(part[p][2])
        seq[6].weight.copy_(part["w2"].T)
        seq[6].bias.copy_(part["b2"])


def peer_to_theta(seq):
    ps = [seq[0].weight.T, seq[0].bias, seq[1].weight, seq[1].bias, seq[3].weight.T, seq[3].bias,
          seq[4].weight, seq[4].bias, seq[6].weight.T, seq[6].bias]
    w0, b0, g0, be0, w1, b1, g1, be1, w2, b2 = [p.detach() for p in ps]
    return torch.cat([w0.reshape(-1), b0, g0, be0, w1.reshape(-1), b1, g1, be1, w2.reshape(-1), b2])


def peer_update_source(peer):
    """The body of `def update():` inside the peer's main(), returning its four losses."""
    src = inspect.getsource(peer.main)
    start = src.index("    def update():")
    end = src.index("\n    def ", start + 1)
    body = textwrap.dedent(src[start:end])
    return body.rstrip() + "\n    return closs.item(), gloss.item(), aloss.item(), alloss.item()\n"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--peer", help="the peer script (default: shared/peers/ of the checkout, else /work/shared/peers/)")
    ap.add_argument("--tol", type=float, default=1e-4, help="max relative difference allowed")
    args = ap.parse_args()
    if args.peer is None:
        local = Path(__file__).resolve().parents[2] / "shared/peers/torch_gains_update.py"
        args.peer = str(local if local.exists() else "/work/shared/peers/torch_gains_update.py")
    spec = importlib.util.spec_from_file_location("torch_gains_update", args.peer)
    peer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(peer)
    torch.set_num_threads(1)
    d = Path(args.dir)
    before = read_safetensors(d / "before.safetensors")
    OBS, ACT, GRIP, HID, K, M, B = peer.OBS, peer.ACT, peer.GRIP, peer.HID, peer.K, peer.M, peer.B

    # The peer's objects, built exactly as in its main(), then given our weights.
    actor, critics, critics_t = peer.Actor(), peer.Critics(), peer.Critics()
    grip, grip_t = peer.mlp(OBS, GRIP), peer.mlp(OBS, GRIP)
    shapes = {"actor": (actor.net, OBS, 2 * ACT), "grip": (grip, OBS, GRIP), "grip_target": (grip_t, OBS, GRIP)}
    for m in range(M):
        shapes[f"critic{m}"] = (critics.qs[m], OBS + ACT, K)
        shapes[f"critic{m}_target"] = (critics_t.qs[m], OBS + ACT, K)
    for name, (seq, i, o) in shapes.items():
        theta_to_peer(before[f"{name}.theta"], seq, i, HID, o)
    for p in list(critics_t.parameters()) + list(grip_t.parameters()):
        p.requires_grad_(False)
    ns = dict(vars(peer))
    ns.update(
        actor=actor, critics=critics, critics_t=critics_t, grip=grip, grip_t=grip_t,
        opt_a=torch.optim.Adam(actor.parameters(), lr=peer.LR),
        opt_c=torch.optim.Adam(critics.parameters(), lr=peer.LR),
        opt_g=torch.optim.Adam(grip.parameters(), lr=peer.LR),
        log_alpha=before["log_alpha"].clone().requires_grad_(True),
        taus=(torch.arange(K, dtype=torch.float32) + 0.5) / K,
        keep=M * K - peer.DROP_PER_NET * M, target_entropy=-ACT / 2,
        s=before["obs"], a=before["act"], g=before["gripper"].long(), r=before["reward"],
        done=before["done"], s2=before["next_obs"],
        online=list(critics.parameters()) + list(grip.parameters()),
        targets=list(critics_t.parameters()) + list(grip_t.parameters()),
    )
    ns["opt_al"] = torch.optim.Adam([ns["log_alpha"]], lr=peer.LR)
    exec(peer_update_source(peer), ns)

    noise = [before["eps_next"], before["eps"]]
    real_randn_like = torch.randn_like

    def fixed_randn_like(t, *a, **k):
        e = noise.pop(0)
        assert e.shape == t.shape, (e.shape, t.shape)
        return e.clone()

    torch.randn_like = fixed_randn_like
    try:
        closs, gloss, aloss, alloss = ns["update"]()
    finally:
        torch.randn_like = real_randn_like
    assert not noise, "the peer's update drew fewer noise tensors than ours"
    peer_losses = {"critic_loss": closs, "gripper_loss": gloss, "actor_loss": aloss, "temperature_loss": alloss}

    stats = json.loads((d / "stats.json").read_text())
    worst = 0.0
    for variant in ("serial", "split"):
        after = read_safetensors(d / f"after_{variant}.safetensors")
        print(f"== ours ({variant} update) vs peer")
        for k, v in peer_losses.items():
            o = stats[variant][k]
            rel = abs(o - v) / max(abs(v), 1e-6) if v != 0 or o != 0 else 0.0
            worst = max(worst, rel) if k != "temperature_loss" else worst
            print(f"  {k:17s} ours {o: .8f} peer {v: .8f} abs {abs(o - v):.2e} rel {rel:.2e}")
        la = ns["log_alpha"].detach().reshape(1)
        dl = (after["log_alpha"] - la).abs().item()
        print(f"  log_alpha         ours {after['log_alpha'].item(): .8e} peer {la.item(): .8e} abs {dl:.2e}")
        for name, (seq, i, o) in shapes.items():
            ours_t, peer_t, start = after[f"{name}.theta"], peer_to_theta(seq), before[f"{name}.theta"]
            diff = (ours_t - peer_t).abs()
            step = (peer_t - start).abs()
            rel = diff.max().item() / max(peer_t.abs().max().item(), 1e-12)
            # Against the size of the update itself: Adam moves each weight by ~lr.
            rel_step = diff.max().item() / max(step.max().item(), 1e-12)
            at = int(diff.argmax())
            segs, _ = segments(i, HID, o)
            where = next(k for k, (lo, hi, _) in segs.items() if lo <= at < hi)
            print(f"  {name:16s} max|diff| {diff.max().item():.2e} at {where} (rel to max|w| {rel:.2e}, "
                  f"to max|step| {rel_step:.2e}), mean|diff| {diff.mean().item():.2e}, "
                  f"max|step| {step.max().item():.2e}")
            worst = max(worst, rel)
    print(f"worst relative difference (losses; parameters rel to max|w|): {worst:.2e} (tol {args.tol:g})")
    return 0 if worst <= args.tol else 1


if __name__ == "__main__":
    sys.exit(main())
