# Critic landscape at the policy's own states: Q_min(s, a) over a grid of actions.
import json, struct, sys, csv
import numpy as np
run, trace = sys.argv[1], sys.argv[2]
f = open(f'{run}/checkpoints/latest.safetensors', 'rb'); n = struct.unpack('<Q', f.read(8))[0]
h = json.loads(f.read(n)); base = 8 + n
def t(name):
    v = h[name]; a, b = v['data_offsets']; f.seek(base + a)
    return np.frombuffer(f.read(b - a), dtype=np.float32)
import tomllib
cfg = tomllib.load(open(f'{run}/config.toml', 'rb'))['agent']
shift, scale = np.array(cfg['obs_shift']), np.array(cfg['obs_scale'])
H = cfg['hidden']
def mlp(theta, inp, out):
    i = 0
    def take(k):
        nonlocal i; v = theta[i:i+k]; i += k; return v
    W0 = take(inp*H).reshape(inp, H); b0, g0, be0 = take(H), take(H), take(H)
    W1 = take(H*H).reshape(H, H); b1, g1, be1 = take(H), take(H), take(H)
    W2 = take(H*out).reshape(H, out); b2 = take(out)
    assert i == len(theta)
    def ln(x, g, b):
        m = x.mean(-1, keepdims=True); v = ((x-m)**2).mean(-1, keepdims=True)
        return (x-m)/np.sqrt(v+1e-5)*g + b
    silu = lambda x: x/(1+np.exp(-x))
    def fwd(x):
        x = silu(ln(x@W0+b0, g0, be0)); x = silu(ln(x@W1+b1, g1, be1)); return x@W2+b2
    return fwd
od, ad, K = cfg['obs_dim'], cfg['act_dim'], cfg['quantiles']
critics = [mlp(t(f'net.critic{m}.theta'), od+ad, K) for m in range(cfg['critics'])]
actor = mlp(t('net.actor_avg.theta'), od, 2*ad)
g = np.linspace(-1, 1, 11); A = np.array(np.meshgrid(g, g, g, indexing='ij')).reshape(3, -1).T
rows = list(csv.DictReader(open(trace)))
obs_cols = [c for c in rows[0] if c.startswith('p_')]
def q(s, acts):
    x = np.concatenate([np.repeat(((s-shift)*scale)[None], len(acts), 0), acts], 1)
    return np.min([c(x).mean(1) for c in critics], 0)
for ep in sorted(set(r['episode'] for r in rows)):
    r = [x for x in rows if x['episode'] == ep]
    for step in (len(r)//2, len(r)-1):
        x = r[step]; s = np.array([float(x[c]) for c in obs_cols])
        a_pi = np.tanh(actor(((s-shift)*scale)[None])[0, :ad])
        e = np.array([float(x['e.dx']), float(x['e.dy']), float(x['e.dz'])])
        qs = q(s, A); best = A[qs.argmax()]
        qpi, qe = q(s, a_pi[None])[0], q(s, e[None])[0]
        # gradient of Q at pi's action, numerically
        d = 1e-2; grad = np.array([(q(s, (a_pi+d*np.eye(3)[k])[None])[0]-q(s, (a_pi-d*np.eye(3)[k])[None])[0])/(2*d) for k in range(3)])
        print(f'ep {ep} step {step}: a_pi {np.round(a_pi,2)} Q {qpi:.2f} | expert {np.round(e,2)} Q {qe:.2f} | grid best {best} Q {qs.max():.2f}, grid min {qs.min():.2f} | dQ/da at pi {np.round(grad,2)}')
print('--- actor outputs (mu, log_std) at the hovering states, averaged and latest')
latest = mlp(t('net.actor.theta'), od, 2*ad)
for ep in sorted(set(r['episode'] for r in rows)):
    r = [x for x in rows if x['episode'] == ep]
    x = r[-1]; s = np.array([float(x[c]) for c in obs_cols]); ns = ((s-shift)*scale)
    print(ep, 'avg', np.round(actor(ns[None])[0], 3), 'latest', np.round(latest(ns[None])[0], 3), 'max |norm obs|', np.round(np.abs(ns).max(), 1))
