//! The role policy's forward pass (`docs/ARCHITECTURE.md`, §2, "Role policy"): an MLP trunk on
//! the flat observation, a residual multi-head self-attention branch over the tokens, and a tanh
//! head squashed to the vehicle's action limits. The network is specified in `weights/FORMAT.md`.
//!
//! [`Policy::new`] takes a validated [`WeightFile`], rearranges its parameters for speed and sizes
//! every buffer for [`MAX_CAVS`] CAVs; [`Policy::forward`] then runs a batch of observations (the
//! CAVs of one frame that share this role) without touching the heap.
//!
//! Two things are done at load time that make the hot path cheaper without changing its result:
//! the weights are packed into panels for the kernel, and the token embedding is folded into the
//! query, key and value projections (the embedding is linear, so `W_k (W_e t + b_e) + b_k =
//! (W_k W_e) t + (W_k b_e + b_k)`, computed in f64). [`reference_forward`] is the plain,
//! unfolded f64 implementation of FORMAT.md that the tests hold this one to.
//!
//! ```
//! use runtime::obs::Observation;
//! use runtime::policy::{random_weights, Action, Architecture, Policy};
//! use weights::Role;
//!
//! let file = random_weights(Role::Left, 7, &Architecture::default());
//! let mut policy = Policy::new(&file).unwrap();
//! let obs = [Observation::ZERO; 2];
//! let mut actions = [Action::default(); 2];
//! policy.forward(&obs, &mut actions).unwrap();
//! assert!(actions.iter().all(|a| a.accel.is_finite() && a.steer_rate.is_finite()));
//! ```

mod kernel;
mod reference;

use core::fmt;

pub use kernel::Kernel;
pub use reference::reference_forward;
use weights::{Expectations, Header, Role, Tensor, TensorName, WeightFile, WeightsError};

use crate::obs::{
    self, Observation, EGO_DIM, K_VEH, N_TOKENS, OBS_DIM, PED_AT, PED_DIM, P_PED, VEH_AT, VEH_DIM,
};
use crate::rng::Rng;
use crate::wire::MAX_CAVS;

/// Widest hidden layer the runtime runs.
pub const MAX_HIDDEN_WIDTH: u32 = 1024;
/// Widest attention branch the runtime runs.
pub const MAX_D_MODEL: u32 = 256;
/// Most attention heads the runtime runs.
pub const MAX_HEADS: u32 = 8;

/// What the runtime can run: its observation layout and capacity. Weight files are read against
/// this.
pub fn expectations() -> Expectations {
    Expectations {
        layout_hash: obs::LAYOUT_HASH,
        obs_dim: OBS_DIM as u32,
        ego_dim: EGO_DIM as u32,
        veh_dim: VEH_DIM as u32,
        ped_dim: PED_DIM as u32,
        veh_tokens: K_VEH as u32,
        ped_tokens: P_PED as u32,
        max_hidden_width: MAX_HIDDEN_WIDTH,
        max_d_model: MAX_D_MODEL,
        max_heads: MAX_HEADS,
    }
}

/// Reads and validates a weight file's bytes against the runtime's [`expectations`].
pub fn parse_weights(bytes: &[u8]) -> Result<WeightFile, WeightsError> {
    WeightFile::parse(bytes, &expectations())
}

/// Why a directory of role policies could not be loaded.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LoadError {
    /// The file could not be read.
    Io {
        /// The role whose file it is.
        role: Role,
        /// What the OS said.
        kind: std::io::ErrorKind,
    },
    /// The file was read but refused.
    Policy {
        /// The role whose file it is.
        role: Role,
        /// Why.
        error: PolicyError,
    },
}

impl fmt::Display for LoadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            LoadError::Io { role, kind } => write!(f, "{role}.rsuw: cannot read: {kind}"),
            LoadError::Policy { role, error } => write!(f, "{role}.rsuw: {error}"),
        }
    }
}

impl std::error::Error for LoadError {}

/// Reads `left.rsuw`, `straight.rsuw` and `right.rsuw` from a directory, each validated and
/// checked to be trained for its role (the trainer starts from such files). Set-up only.
pub fn read_dir(dir: &std::path::Path) -> Result<[WeightFile; 3], LoadError> {
    let read = |role: Role| -> Result<WeightFile, LoadError> {
        let path = dir.join(format!("{}.rsuw", role.name())); // ok: set-up
        let bytes = std::fs::read(&path).map_err(|e| LoadError::Io {
            role,
            kind: e.kind(),
        })?;
        let file = parse_weights(&bytes).map_err(|e| LoadError::Policy {
            role,
            error: e.into(),
        })?;
        if file.header.role != role {
            let error = PolicyError::RoleMismatch {
                expected: role,
                found: file.header.role,
            };
            return Err(LoadError::Policy { role, error });
        }
        Ok(file)
    };
    Ok([read(Role::Left)?, read(Role::Straight)?, read(Role::Right)?])
}

/// Loads the three role policies of a directory ([`read_dir`], then [`Policy::new`]). Set-up
/// only: reads files and allocates.
pub fn load_dir(dir: &std::path::Path) -> Result<[Policy; 3], LoadError> {
    from_files(&read_dir(dir)?)
}

/// The three role policies from weight files in memory (left, straight, right, as [`read_dir`]
/// returns them; each checked to be trained for its place). Set-up only: allocates.
pub fn from_files(files: &[WeightFile; 3]) -> Result<[Policy; 3], LoadError> {
    let make = |f: &WeightFile, role: Role| {
        if f.header.role != role {
            let error = PolicyError::RoleMismatch {
                expected: role,
                found: f.header.role,
            };
            return Err(LoadError::Policy { role, error });
        }
        Policy::new(f).map_err(|error| LoadError::Policy { role, error })
    };
    Ok([
        make(&files[0], Role::Left)?,
        make(&files[1], Role::Straight)?,
        make(&files[2], Role::Right)?,
    ])
}

/// Writes weight files into `dir` (created if missing) as `ROLE.rsuw`, the layout
/// [`read_dir`] and [`load_dir`] read.
pub fn write_dir(dir: &std::path::Path, files: &[WeightFile]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    for f in files {
        let bytes = f
            .to_bytes()
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string()))?;
        std::fs::write(dir.join(format!("{}.rsuw", f.header.role.name())), bytes)?;
    }
    Ok(())
}

/// One CAV's action (paper eq. 2), within the limits of the weight file.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Action {
    /// Longitudinal acceleration, m/s².
    pub accel: f32,
    /// Steering angular velocity, rad/s.
    pub steer_rate: f32,
}

/// Why a policy could not be built or run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PolicyError {
    /// The weight file does not fit the runtime (its error says how).
    Weights(WeightsError),
    /// More observations in one call than [`MAX_CAVS`].
    BatchTooLarge {
        /// Observations passed.
        batch: usize,
    },
    /// The action slice is shorter than the observation slice.
    OutputTooShort {
        /// Observations passed.
        batch: usize,
        /// Actions room.
        room: usize,
    },
    /// The network produced NaN or infinity for one CAV (never expected from finite weights and
    /// a valid observation; reported instead of sent).
    NonFiniteOutput {
        /// The CAV's index in the batch.
        index: u8,
    },
    /// A policy was given for one role's slot but was trained for another.
    RoleMismatch {
        /// The slot.
        expected: Role,
        /// The file's role.
        found: Role,
    },
}

impl fmt::Display for PolicyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            PolicyError::Weights(WeightsError::LayoutHashMismatch { file, reader }) => {
                match crate::obs::KNOWN_LAYOUTS.iter().find(|l| l.1 == file) {
                    Some(&(version, _)) => write!(
                        f,
                        "weight file: trained on observation layout v{version} (hash {file:016x}); \
                         this runtime builds v{} (hash {reader:016x}): retrain with rsu-train all, \
                         or use this version's weights/default",
                        crate::obs::LAYOUT_VERSION
                    ),
                    None => write!(
                        f,
                        "weight file: {}",
                        WeightsError::LayoutHashMismatch { file, reader }
                    ),
                }
            }
            PolicyError::Weights(e) => write!(f, "weight file: {e}"),
            PolicyError::BatchTooLarge { batch } => {
                write!(f, "batch of {batch} observations, at most {MAX_CAVS}")
            }
            PolicyError::OutputTooShort { batch, room } => {
                write!(f, "{batch} observations but room for {room} actions")
            }
            PolicyError::NonFiniteOutput { index } => {
                write!(f, "policy output for CAV #{index} is not finite")
            }
            PolicyError::RoleMismatch { expected, found } => {
                write!(f, "expected a {expected} policy, the file is for {found}")
            }
        }
    }
}

impl std::error::Error for PolicyError {}

impl From<WeightsError> for PolicyError {
    fn from(e: WeightsError) -> Self {
        PolicyError::Weights(e)
    }
}

/// A linear layer `y = W x + b`, with `W` packed for the kernel ([`kernel::pack`]).
#[derive(Clone, Debug)]
struct Dense {
    n_in: usize,
    n_out: usize,
    /// `W`, packed.
    wt: Vec<f32>,
    b: Vec<f32>,
}

impl Dense {
    /// From `W` as `[n_out][n_in]` f64 values and `b`.
    fn from_rows(n_out: usize, n_in: usize, w: &[f64], b: &[f64]) -> Dense {
        Dense {
            n_in,
            n_out,
            wt: kernel::pack(w, n_out, n_in),
            b: b.iter().map(|&v| v as f32).collect(),
        }
    }

    fn from_tensors(w: &Tensor, b: &Tensor) -> Dense {
        let (n_out, n_in) = (w.shape.dims[0] as usize, w.shape.dims[1] as usize);
        let wf: Vec<f64> = w.data.iter().map(|&v| f64::from(v)).collect();
        let bf: Vec<f64> = b.data.iter().map(|&v| f64::from(v)).collect();
        Dense::from_rows(n_out, n_in, &wf, &bf)
    }
}

/// The attention branch with the embedding folded in.
#[derive(Clone, Debug)]
struct Attention {
    d: usize,
    heads: usize,
    /// Ego token → query, already scaled by `1/sqrt(d/heads)`.
    q: Dense,
    /// Per token type → `[k ‖ v]` (2d outputs).
    kv_ego: Dense,
    kv_veh: Dense,
    kv_ped: Dense,
    out: Dense,
}

/// Buffers for one forward call, sized at construction.
#[derive(Clone, Debug)]
struct Scratch {
    x: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
    head: Vec<f32>,
    ego_tok: [[f32; EGO_DIM]; MAX_CAVS],
    veh_tok: [[f32; VEH_DIM]; MAX_CAVS * K_VEH],
    ped_tok: [[f32; PED_DIM]; MAX_CAVS * P_PED],
    q: Vec<f32>,
    kv_ego: Vec<f32>,
    kv_veh: Vec<f32>,
    kv_ped: Vec<f32>,
    u: Vec<f32>,
    branch: Vec<f32>,
    /// For each CAV, the rows of its present vehicle / pedestrian tokens.
    /// The kernel's live-input list.
    live: Vec<u16>,
    veh_rows: [[u8; K_VEH]; MAX_CAVS],
    veh_len: [u8; MAX_CAVS],
    ped_rows: [[u8; P_PED]; MAX_CAVS],
    ped_len: [u8; MAX_CAVS],
}

/// A role policy ready to run: weights rearranged and every buffer sized for [`MAX_CAVS`].
#[derive(Clone, Debug)]
pub struct Policy {
    header: Header,
    kernel: Kernel,
    trunk: Vec<Dense>,
    head: Dense,
    attention: Option<Attention>,
    scratch: Scratch,
}

fn tensor<'a>(file: &'a WeightFile, name: &str) -> Result<&'a Tensor, PolicyError> {
    file.tensor(name).ok_or_else(|| {
        let name = TensorName::new(name).unwrap_or_else(|| unreachable!("fixed names are valid"));
        PolicyError::Weights(WeightsError::MissingTensor { name })
    })
}

fn to_f64(t: &Tensor) -> Vec<f64> {
    t.data.iter().map(|&v| f64::from(v)).collect()
}

/// `A · B` for row-major `A: [n][m]`, `B: [m][p]`.
fn matmul(a: &[f64], b: &[f64], n: usize, m: usize, p: usize) -> Vec<f64> {
    let mut c = vec![0.0; n * p];
    for i in 0..n {
        for k in 0..m {
            let aik = a[i * m + k];
            for j in 0..p {
                c[i * p + j] += aik * b[k * p + j];
            }
        }
    }
    c
}

/// `A · v + c` for row-major `A: [n][m]`.
fn matvec_add(a: &[f64], v: &[f64], c: &[f64], n: usize, m: usize) -> Vec<f64> {
    (0..n)
        .map(|i| c[i] + (0..m).map(|k| a[i * m + k] * v[k]).sum::<f64>())
        .collect()
}

impl Policy {
    /// Builds a policy from a weight file, with the fastest kernel this CPU has.
    ///
    /// The file is re-checked against the runtime's [`expectations`] (a [`WeightFile`] can be
    /// built in memory without going through the reader).
    pub fn new(file: &WeightFile) -> Result<Policy, PolicyError> {
        Policy::with_kernel(file, Kernel::detect())
    }

    /// Builds a policy that uses the given kernel (falls back to [`Kernel::Portable`] if the CPU
    /// lacks it).
    pub fn with_kernel(file: &WeightFile, kernel: Kernel) -> Result<Policy, PolicyError> {
        // Round-trip through the validating reader: one set of rules, whatever the file's origin.
        let bytes = file.to_bytes()?;
        let file = parse_weights(&bytes)?;
        let h = file.header;
        let kernel = if kernel.is_supported() {
            kernel
        } else {
            Kernel::Portable
        };
        let mut trunk = Vec::with_capacity(h.hidden().len());
        for i in 0..h.hidden().len() {
            let w = tensor(&file, &format!("trunk.{i}.weight"))?; // ok: set-up, not the hot path
            let b = tensor(&file, &format!("trunk.{i}.bias"))?; // ok: set-up
            trunk.push(Dense::from_tensors(w, b));
        }
        let head = Dense::from_tensors(tensor(&file, "head.weight")?, tensor(&file, "head.bias")?);
        // A branch whose output projection is all zeros adds exactly zero to the trunk (its
        // inputs are finite: observations are validated and the softmax weights are bounded),
        // so it is not run: an offline actor, whose branch starts at zero, costs what an MLP
        // costs. The file still has, and `rsu inspect` still shows, the branch.
        let zero_out = ["attn.out.weight", "attn.out.bias"].iter().all(|n| {
            file.tensor(n)
                .is_some_and(|t| t.data.iter().all(|&v| v == 0.0))
        });
        let attention = if h.has_attention() && !zero_out {
            Some(Policy::fold_attention(&file)?)
        } else {
            None
        };
        let width = h.hidden().iter().copied().max().unwrap_or(0) as usize;
        let d = h.d_model as usize;
        let scratch = Scratch {
            x: vec![0.0; MAX_CAVS * OBS_DIM],
            a: vec![0.0; MAX_CAVS * width],
            b: vec![0.0; MAX_CAVS * width],
            head: vec![0.0; MAX_CAVS * 2],
            ego_tok: [[0.0; EGO_DIM]; MAX_CAVS],
            veh_tok: [[0.0; VEH_DIM]; MAX_CAVS * K_VEH],
            ped_tok: [[0.0; PED_DIM]; MAX_CAVS * P_PED],
            q: vec![0.0; MAX_CAVS * d],
            kv_ego: vec![0.0; MAX_CAVS * 2 * d],
            kv_veh: vec![0.0; MAX_CAVS * K_VEH * 2 * d],
            kv_ped: vec![0.0; MAX_CAVS * P_PED * 2 * d],
            u: vec![0.0; MAX_CAVS * d],
            branch: vec![0.0; MAX_CAVS * width],
            live: vec![0; width.max(OBS_DIM).max(d)],
            veh_rows: [[0; K_VEH]; MAX_CAVS],
            veh_len: [0; MAX_CAVS],
            ped_rows: [[0; P_PED]; MAX_CAVS],
            ped_len: [0; MAX_CAVS],
        };
        Ok(Policy {
            header: h,
            kernel,
            trunk,
            head,
            attention,
            scratch,
        })
    }

    fn fold_attention(file: &WeightFile) -> Result<Attention, PolicyError> {
        let h = file.header;
        let (d, heads) = (h.d_model as usize, h.heads as usize);
        let scale = 1.0 / ((d / heads) as f64).sqrt();
        let wq = to_f64(tensor(file, "attn.q.weight")?);
        let bq = to_f64(tensor(file, "attn.q.bias")?);
        let wk = to_f64(tensor(file, "attn.k.weight")?);
        let bk = to_f64(tensor(file, "attn.k.bias")?);
        let wv = to_f64(tensor(file, "attn.v.weight")?);
        let bv = to_f64(tensor(file, "attn.v.bias")?);
        let fold_kv = |kind: &str, n_in: usize| -> Result<Dense, PolicyError> {
            let we = to_f64(tensor(file, &format!("embed.{kind}.weight"))?); // ok: set-up
            let be = to_f64(tensor(file, &format!("embed.{kind}.bias"))?); // ok: set-up
            let mut w = matmul(&wk, &we, d, d, n_in);
            w.extend(matmul(&wv, &we, d, d, n_in));
            let mut b = matvec_add(&wk, &be, &bk, d, d);
            b.extend(matvec_add(&wv, &be, &bv, d, d));
            Ok(Dense::from_rows(2 * d, n_in, &w, &b))
        };
        let we = to_f64(tensor(file, "embed.ego.weight")?);
        let be = to_f64(tensor(file, "embed.ego.bias")?);
        let n_ego = h.ego_dim as usize;
        let q_w: Vec<f64> = matmul(&wq, &we, d, d, n_ego)
            .into_iter()
            .map(|v| v * scale)
            .collect();
        let q_b: Vec<f64> = matvec_add(&wq, &be, &bq, d, d)
            .into_iter()
            .map(|v| v * scale)
            .collect();
        Ok(Attention {
            d,
            heads,
            q: Dense::from_rows(d, n_ego, &q_w, &q_b),
            kv_ego: fold_kv("ego", n_ego)?,
            kv_veh: fold_kv("veh", h.veh_dim as usize)?,
            kv_ped: fold_kv("ped", h.ped_dim as usize)?,
            out: Dense::from_tensors(
                tensor(file, "attn.out.weight")?,
                tensor(file, "attn.out.bias")?,
            ),
        })
    }

    /// The weight file's header.
    pub fn header(&self) -> &Header {
        &self.header
    }

    /// The role this policy drives.
    pub fn role(&self) -> Role {
        self.header.role
    }

    /// The kernel in use.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Whether the forward pass runs an attention branch: false for a file without one, and for
    /// one whose branch is identically zero (all-zero output projection), which is skipped.
    pub fn runs_attention(&self) -> bool {
        self.attention.is_some()
    }

    /// Runs the network on each observation and writes its action. Allocation-free.
    ///
    /// `obs.len()` may be 0 to [`MAX_CAVS`]; `actions` needs at least as many entries.
    pub fn forward(
        &mut self,
        obs: &[Observation],
        actions: &mut [Action],
    ) -> Result<(), PolicyError> {
        let n = obs.len();
        if n > MAX_CAVS {
            return Err(PolicyError::BatchTooLarge { batch: n });
        }
        if actions.len() < n {
            return Err(PolicyError::OutputTooShort {
                batch: n,
                room: actions.len(),
            });
        }
        if n == 0 {
            return Ok(());
        }
        let k = self.kernel;
        let s = &mut self.scratch;
        for (row, o) in s.x.chunks_exact_mut(OBS_DIM).zip(obs) {
            row.copy_from_slice(&o.values);
        }
        // Trunk: z_i = relu(W_i z_{i-1} + b_i), ping-ponging between the buffers a and b.
        let mut in_a = None; // None: the input is still in x
        for layer in &self.trunk {
            let (src, dst): (&[f32], &mut [f32]) = match in_a {
                None => (&s.x, &mut s.a),
                Some(true) => (&s.a, &mut s.b),
                Some(false) => (&s.b, &mut s.a),
            };
            k.dense(
                layer,
                &src[..n * layer.n_in],
                n,
                &mut dst[..n * layer.n_out],
                true,
                &mut s.live,
            );
            in_a = Some(!in_a.unwrap_or(false));
        }
        let width = self.header.trunk_out() as usize;
        if let Some(att) = &self.attention {
            attention_branch(k, att, obs, s, width);
            let z = if in_a == Some(true) {
                &mut s.a
            } else {
                &mut s.b
            };
            for (zv, bv) in z[..n * width].iter_mut().zip(&s.branch[..n * width]) {
                *zv += *bv;
            }
        }
        let z = if in_a == Some(true) { &s.a } else { &s.b };
        k.dense(
            &self.head,
            &z[..n * width],
            n,
            &mut s.head[..n * 2],
            false,
            &mut s.live,
        );
        let (lo, hi) = (self.header.action_low, self.header.action_high);
        for (i, (a, y)) in actions
            .iter_mut()
            .zip(s.head.chunks_exact(2))
            .take(n)
            .enumerate()
        {
            let t0 = y[0].tanh();
            let t1 = y[1].tanh();
            a.accel = lo[0] + (t0 + 1.0) * 0.5 * (hi[0] - lo[0]);
            a.steer_rate = lo[1] + (t1 + 1.0) * 0.5 * (hi[1] - lo[1]);
            if !(a.accel.is_finite() && a.steer_rate.is_finite()) {
                return Err(PolicyError::NonFiniteOutput { index: i as u8 });
            }
        }
        Ok(())
    }
}

/// The attention branch for a batch: gathers every CAV's present tokens, projects them with one
/// kernel call per token type, runs the per-CAV softmax and writes `attn.out(u)` into
/// `s.branch`.
fn attention_branch(
    k: Kernel,
    att: &Attention,
    obs: &[Observation],
    s: &mut Scratch,
    width: usize,
) {
    let n = obs.len();
    let (d, dh) = (att.d, att.d / att.heads);
    let (mut nv, mut np) = (0usize, 0usize);
    for (c, o) in obs.iter().enumerate() {
        o.ego_token(&mut s.ego_tok[c]);
        s.veh_len[c] = 0;
        for slot in 0..K_VEH {
            let at = VEH_AT + slot * VEH_DIM;
            if o.values[at] > 0.5 {
                s.veh_tok[nv].copy_from_slice(&o.values[at..at + VEH_DIM]);
                s.veh_rows[c][s.veh_len[c] as usize] = nv as u8;
                s.veh_len[c] += 1;
                nv += 1;
            }
        }
        s.ped_len[c] = 0;
        for slot in 0..P_PED {
            let at = PED_AT + slot * PED_DIM;
            if o.values[at] > 0.5 {
                s.ped_tok[np].copy_from_slice(&o.values[at..at + PED_DIM]);
                s.ped_rows[c][s.ped_len[c] as usize] = np as u8;
                s.ped_len[c] += 1;
                np += 1;
            }
        }
    }
    k.dense(
        &att.q,
        s.ego_tok[..n].as_flattened(),
        n,
        &mut s.q[..n * d],
        false,
        &mut s.live,
    );
    k.dense(
        &att.kv_ego,
        s.ego_tok[..n].as_flattened(),
        n,
        &mut s.kv_ego[..n * 2 * d],
        false,
        &mut s.live,
    );
    if nv > 0 {
        k.dense(
            &att.kv_veh,
            s.veh_tok[..nv].as_flattened(),
            nv,
            &mut s.kv_veh[..nv * 2 * d],
            false,
            &mut s.live,
        );
    }
    if np > 0 {
        k.dense(
            &att.kv_ped,
            s.ped_tok[..np].as_flattened(),
            np,
            &mut s.kv_ped[..np * 2 * d],
            false,
            &mut s.live,
        );
    }
    let mut scores = [0.0f32; N_TOKENS];
    for c in 0..n {
        let q = &s.q[c * d..(c + 1) * d];
        // Token c's [k ‖ v] rows, ego first.
        let kv_row = |t: usize| -> &[f32] {
            if t == 0 {
                &s.kv_ego[c * 2 * d..(c + 1) * 2 * d]
            } else if t <= s.veh_len[c] as usize {
                let r = s.veh_rows[c][t - 1] as usize;
                &s.kv_veh[r * 2 * d..(r + 1) * 2 * d]
            } else {
                let r = s.ped_rows[c][t - 1 - s.veh_len[c] as usize] as usize;
                &s.kv_ped[r * 2 * d..(r + 1) * 2 * d]
            }
        };
        let tokens = 1 + s.veh_len[c] as usize + s.ped_len[c] as usize;
        let u = &mut s.u[c * d..(c + 1) * d];
        for h in 0..att.heads {
            let cols = h * dh..(h + 1) * dh;
            let qh = &q[cols.clone()];
            let mut max = f32::NEG_INFINITY;
            for (t, sc) in scores.iter_mut().enumerate().take(tokens) {
                let kh = &kv_row(t)[cols.clone()];
                *sc = dot(qh, kh);
                max = max.max(*sc);
            }
            let mut sum = 0.0;
            for sc in scores.iter_mut().take(tokens) {
                *sc = (*sc - max).exp();
                sum += *sc;
            }
            let inv = 1.0 / sum;
            let uh = &mut u[cols.clone()];
            uh.fill(0.0);
            for (t, &w) in scores.iter().enumerate().take(tokens) {
                let vh = &kv_row(t)[d + h * dh..d + (h + 1) * dh];
                for (x, v) in uh.iter_mut().zip(vh) {
                    *x += w * inv * v;
                }
            }
        }
    }
    k.dense(
        &att.out,
        &s.u[..n * d],
        n,
        &mut s.branch[..n * width],
        false,
        &mut s.live,
    );
}

/// A dot product with 8 independent partial sums, so it vectorises instead of waiting on one
/// chain of dependent additions.
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (xa, xb) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += xa[l] * xb[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The deployed action limits' lower ends: acceleration (m/s²), steering rate (rad/s). The
/// trainer writes them into every weight file it makes; the plant's RL interface offers them as
/// its action space.
pub const ACTION_LOW: [f32; 2] = [-6.0, -0.6];
/// The deployed action limits' upper ends (see [`ACTION_LOW`]).
pub const ACTION_HIGH: [f32; 2] = [3.0, 0.6];

/// The architecture of generated weights.
#[derive(Clone, Debug, PartialEq)]
pub struct Architecture {
    /// Hidden widths of the trunk (1 to 4 layers).
    pub hidden: Vec<u32>,
    /// Attention width (0: no attention branch).
    pub d_model: u32,
    /// Attention heads (0 when `d_model` is 0).
    pub heads: u32,
    /// Action lower limits: acceleration (m/s²), steering rate (rad/s).
    pub action_low: [f32; 2],
    /// Action upper limits.
    pub action_high: [f32; 2],
}

impl Default for Architecture {
    /// The deployed shape: trunk [256, 256], attention 64 wide with 4 heads, acceleration
    /// −6…3 m/s², steering rate ±0.6 rad/s.
    fn default() -> Self {
        Architecture {
            hidden: vec![256, 256],
            d_model: 64,
            heads: 4,
            action_low: ACTION_LOW,
            action_high: ACTION_HIGH,
        }
    }
}

impl Architecture {
    /// The weight-file header of this architecture for a role, on the runtime's observation
    /// layout.
    pub fn header(&self, role: Role) -> Header {
        let mut hidden = [0u32; weights::MAX_HIDDEN_LAYERS];
        for (h, &w) in hidden.iter_mut().zip(&self.hidden) {
            *h = w;
        }
        Header {
            role,
            layout_hash: obs::LAYOUT_HASH,
            obs_dim: OBS_DIM as u32,
            ego_dim: EGO_DIM as u32,
            veh_dim: VEH_DIM as u32,
            ped_dim: PED_DIM as u32,
            veh_tokens: K_VEH as u32,
            ped_tokens: P_PED as u32,
            action_dim: weights::ACTION_DIM,
            hidden,
            hidden_layers: self.hidden.len() as u32,
            d_model: self.d_model,
            heads: self.heads,
            action_low: self.action_low,
            action_high: self.action_high,
        }
    }
}

/// Seeded random weights for a role: every weight uniform in `±1/sqrt(fan_in)` (PyTorch's
/// default for linear layers), biases likewise. Unlike a trainer's initialisation, the attention
/// output projection is random too (not zero), so tests and benchmarks exercise the branch.
pub fn random_weights(role: Role, seed: u64, arch: &Architecture) -> WeightFile {
    let mut rng = Rng::new(seed ^ (0x5157_0000 + role as u64));
    let mut file = WeightFile::zeros(arch.header(role));
    let mut fan_in = 1;
    for t in &mut file.tensors {
        // Tensors come as (weight, bias) pairs: a bias takes its weight's fan-in.
        if t.shape.rank() == 2 {
            fan_in = t.shape.dims[1];
        }
        let bound = 1.0 / f64::from(fan_in.max(1)).sqrt();
        for v in &mut t.data {
            *v = rng.range(-bound, bound) as f32;
        }
    }
    file
}

/// Weights whose policy ignores its input and always commands `accel` (m/s²) and `steer_rate`
/// (rad/s), within the limits: every weight zero, the head's bias set so the squashed output is
/// that action. A predictable stand-in policy for fault tests (a CAV on a straight route keeps
/// its lane and speed); `None` if the action is not strictly inside the limits.
pub fn constant_weights(
    role: Role,
    arch: &Architecture,
    accel: f32,
    steer_rate: f32,
) -> Option<WeightFile> {
    let (lo, hi) = (arch.action_low, arch.action_high);
    let mut bias = [0.0f32; 2];
    for (i, a) in [accel, steer_rate].into_iter().enumerate() {
        let t = (a - lo[i]) / (hi[i] - lo[i]) * 2.0 - 1.0;
        if !(t.is_finite() && t.abs() < 1.0) {
            return None;
        }
        bias[i] = t.atanh();
    }
    let mut file = WeightFile::zeros(arch.header(role));
    let head = file
        .tensors
        .iter_mut()
        .find(|t| t.name.as_str() == "head.bias")?;
    head.data.copy_from_slice(&bias);
    Some(file)
}

#[cfg(test)]
mod tests;
