//! The plain f64 implementation of the network exactly as `weights/FORMAT.md` writes it: no
//! folding, no transposes, no tiles. It is the yardstick for [`super::Policy::forward`] and is
//! not meant to be fast.

use weights::WeightFile;

use crate::obs::Observation;

fn param(file: &WeightFile, name: &str) -> Vec<f64> {
    file.tensor(name)
        .map(|t| t.data.iter().map(|&v| f64::from(v)).collect())
        .unwrap_or_default()
}

/// `W x + b` with `W` row-major `[b.len()][x.len()]`.
fn linear(w: &[f64], b: &[f64], x: &[f64]) -> Vec<f64> {
    b.iter()
        .enumerate()
        .map(|(o, bo)| {
            bo + x
                .iter()
                .enumerate()
                .map(|(i, xi)| w[o * x.len() + i] * xi)
                .sum::<f64>()
        })
        .collect()
}

/// The action `[acceleration, steering rate]` the network of `file` gives for `obs`, in f64.
///
/// `file` must be a valid weight file on the runtime's observation layout (as
/// [`super::parse_weights`] returns).
pub fn reference_forward(file: &WeightFile, obs: &Observation) -> [f64; 2] {
    let h = &file.header;
    let mut z: Vec<f64> = obs.values.iter().map(|&v| f64::from(v)).collect();
    for i in 0..h.hidden().len() {
        let w = param(file, &format!("trunk.{i}.weight"));
        let b = param(file, &format!("trunk.{i}.bias"));
        z = linear(&w, &b, &z).into_iter().map(|v| v.max(0.0)).collect();
    }
    if h.d_model > 0 {
        let (d, heads) = (h.d_model as usize, h.heads as usize);
        let dh = d / heads;
        let t = obs.tokens();
        // Tokens in order with their type, and the mask.
        let mut toks: Vec<(&str, Vec<f64>)> =
            vec![("ego", t.ego.iter().map(|&v| f64::from(v)).collect())];
        toks.extend(
            t.veh
                .iter()
                .map(|v| ("veh", v.iter().map(|&x| f64::from(x)).collect())),
        );
        toks.extend(
            t.ped
                .iter()
                .map(|v| ("ped", v.iter().map(|&x| f64::from(x)).collect())),
        );
        let emb: Vec<Vec<f64>> = toks
            .iter()
            .map(|(kind, x)| {
                let w = param(file, &format!("embed.{kind}.weight"));
                let b = param(file, &format!("embed.{kind}.bias"));
                linear(&w, &b, x)
            })
            .collect();
        let proj = |name: &str, e: &[f64]| {
            linear(
                &param(file, &format!("attn.{name}.weight")),
                &param(file, &format!("attn.{name}.bias")),
                e,
            )
        };
        let q = proj("q", &emb[0]);
        let ks: Vec<Vec<f64>> = emb.iter().map(|e| proj("k", e)).collect();
        let vs: Vec<Vec<f64>> = emb.iter().map(|e| proj("v", e)).collect();
        let mut u = vec![0.0; d];
        for head in 0..heads {
            let cols = head * dh..(head + 1) * dh;
            let present: Vec<usize> = (0..toks.len()).filter(|&j| t.mask[j]).collect();
            let scores: Vec<f64> = present
                .iter()
                .map(|&j| cols.clone().map(|c| q[c] * ks[j][c]).sum::<f64>() / (dh as f64).sqrt())
                .collect();
            let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let exps: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
            let total: f64 = exps.iter().sum();
            for (&j, e) in present.iter().zip(&exps) {
                for c in cols.clone() {
                    u[c] += e / total * vs[j][c];
                }
            }
        }
        let branch = proj("out", &u);
        for (zi, bi) in z.iter_mut().zip(branch) {
            *zi += bi;
        }
    }
    let y = linear(&param(file, "head.weight"), &param(file, "head.bias"), &z);
    let mut out = [0.0; 2];
    for a in 0..2 {
        let (lo, hi) = (f64::from(h.action_low[a]), f64::from(h.action_high[a]));
        out[a] = lo + (y[a].tanh() + 1.0) / 2.0 * (hi - lo);
    }
    out
}
