//! The native half of the `hil_sim` Python package: `Envs`, a batch of `hil_sim::env::Env`
//! episodes stepped with the GIL released, reading and writing numpy arrays in place through the
//! buffer protocol. The Python half (`python/hil_sim/`) builds the PettingZoo, Gymnasium and
//! vector interfaces on it; nothing here knows about agent names or spaces.
//!
//! Observations are `runtime::obs`' flat vectors, built by `hil_sim::env` from the same BEV frame
//! the RSU would receive — this crate only copies them out.

use pyo3::buffer::PyBuffer;
use pyo3::exceptions::{PyIndexError, PyValueError};
use pyo3::prelude::*;

use hil_sim::config::SimConfig;
use hil_sim::env::{Env, EnvStep};
use hil_sim::episode::Setup;
use hil_sim::record::AgentKind;
use runtime::obs;

/// The most environments one batch holds: each is a whole plant (a few hundred KB).
const MAX_ENVS: usize = 4096;

/// A batch of environments on one map and configuration, each with the same number of CAV
/// slots. Arrays are environment-major: environment `e`'s slot `n` is row `e · cavs + n`.
#[pyclass(module = "hil_sim._hil_sim")]
struct Envs {
    envs: Vec<Env>,
    cavs: usize,
    dt: f64,
}

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// Copies `data` into `buf` (a writable, C-contiguous array of exactly `data.len()` elements),
/// or a `ValueError` naming `what`.
fn write_out<T: pyo3::buffer::Element + Copy>(
    py: Python<'_>,
    buf: &PyBuffer<T>,
    data: &[T],
    what: &str,
) -> PyResult<()> {
    if buf.item_count() != data.len() {
        return Err(value_error(format!(
            "{what}: has {} elements, needs {}",
            buf.item_count(),
            data.len()
        )));
    }
    buf.copy_from_slice(py, data).map_err(|e| {
        value_error(format!(
            "{what}: needs a writable, C-contiguous array of {} elements ({e})",
            data.len()
        ))
    })
}

fn kind_name(k: AgentKind) -> &'static str {
    match k {
        AgentKind::Cav => "cav",
        AgentKind::Car => "car",
        AgentKind::Truck => "truck",
        AgentKind::Bicycle => "bicycle",
        AgentKind::Pedestrian => "pedestrian",
    }
}

impl Envs {
    fn env(&self, e: usize) -> PyResult<&Env> {
        self.envs.get(e).ok_or_else(|| {
            PyIndexError::new_err(format!(
                "environment {e}: the batch has {} (0 to {})",
                self.envs.len(),
                self.envs.len() - 1
            ))
        })
    }

    fn steps(&self) -> impl Iterator<Item = &EnvStep> {
        self.envs.iter().map(Env::last)
    }
}

#[pymethods]
impl Envs {
    /// `n` environments on `map` (`cross4`, `skew`, a built-in CARLA town's junction such as
    /// `town03:730`, or `PATH.net.xml:JUNCTION_ID`) with `cavs` CAV slots each; `config` is the
    /// JSON text `hil-sim --config` takes (`None`: defaults).
    #[new]
    #[pyo3(signature = (map, cavs, n=1, config=None))]
    fn new(map: &str, cavs: usize, n: usize, config: Option<&str>) -> PyResult<Self> {
        if n == 0 || n > MAX_ENVS {
            return Err(value_error(format!(
                "{n} environments: must be 1 to {MAX_ENVS}"
            )));
        }
        let cfg = match config {
            Some(text) => SimConfig::from_json(text).map_err(value_error)?,
            None => SimConfig::default(),
        };
        let dt = cfg.dt;
        let m = hil_sim::map::load(map).map_err(|e| value_error(format!("map {map:?}: {e}")))?;
        let setup = Setup::new(m, cfg);
        let mut first = Env::new(&setup, cavs).map_err(value_error)?;
        // The time limit is a truncation here, so it carries no penalty (`Env` docs).
        first.set_time_limit_penalty(false);
        Ok(Envs {
            envs: vec![first; n],
            cavs,
            dt,
        })
    }

    /// Environments in the batch.
    #[getter]
    fn n(&self) -> usize {
        self.envs.len()
    }

    /// CAV slots per environment.
    #[getter]
    fn cavs(&self) -> usize {
        self.cavs
    }

    /// The simulation step, s (an RSU frame every 0.1 s at the default).
    #[getter]
    fn dt(&self) -> f64 {
        self.dt
    }

    /// Starts episode `seed` in environment `e` (the GIL is released meanwhile).
    fn reset(&mut self, py: Python<'_>, e: usize, seed: u64) -> PyResult<()> {
        self.env(e)?;
        let env = &mut self.envs[e];
        py.detach(|| {
            env.reset(seed);
        });
        Ok(())
    }

    /// One step of every environment whose episode goes on, with `actions` (float32,
    /// `n · cavs · 2`: `[acceleration m/s², steering rate rad/s]` per slot; inactive slots'
    /// entries are not sent), each clipped to `ACTION_LOW … ACTION_HIGH`. After the step, an
    /// environment with no active slot left but its episode not over runs on without actions
    /// until one is (`Env::step_until_observed`). Environments whose episode is over are left as
    /// they are. A non-finite action is a `ValueError` naming its row, before anything is
    /// stepped.
    fn step(&mut self, py: Python<'_>, actions: PyBuffer<f32>) -> PyResult<()> {
        let need = self.envs.len() * self.cavs * 2;
        let a = actions.to_vec(py)?;
        if a.len() != need {
            return Err(value_error(format!(
                "actions: {} values, need {need} ({} environments × {} CAV slots × 2)",
                a.len(),
                self.envs.len(),
                self.cavs
            )));
        }
        if let Some(i) = a.iter().position(|v| !v.is_finite()) {
            return Err(value_error(format!(
                "actions: row {} (environment {}, CAV slot {}) is not finite: {} m/s², {} rad/s",
                i / 2,
                i / 2 / self.cavs,
                i / 2 % self.cavs,
                a[i / 2 * 2],
                a[i / 2 * 2 + 1]
            )));
        }
        // `step_until_observed` clips them to the deployed limits.
        let pairs: Vec<[f32; 2]> = a.chunks_exact(2).map(|p| [p[0], p[1]]).collect();
        let (envs, k) = (&mut self.envs, self.cavs);
        py.detach(|| {
            for (env, act) in envs.iter_mut().zip(pairs.chunks_exact(k)) {
                if !env.last().done {
                    env.step_until_observed(act);
                }
            }
        });
        Ok(())
    }

    /// Copies the last step of every environment into the arrays given: `obs` float32
    /// `n · cavs · OBS_DIM`, `rewards` float32 `n · cavs`, `active` uint8 `n · cavs`, `done`
    /// uint8 `n`.
    fn read(
        &self,
        py: Python<'_>,
        obs: PyBuffer<f32>,
        rewards: PyBuffer<f32>,
        active: PyBuffer<u8>,
        done: PyBuffer<u8>,
    ) -> PyResult<()> {
        let slots = self.envs.len() * self.cavs;
        let mut o = Vec::with_capacity(slots * obs::OBS_DIM);
        let (mut r, mut a) = (Vec::with_capacity(slots), Vec::with_capacity(slots));
        let mut d = Vec::with_capacity(self.envs.len());
        for step in self.steps() {
            d.push(u8::from(step.done));
            for n in 0..self.cavs {
                o.extend_from_slice(&step.obs[n].values);
                r.push(step.rewards[n]);
                a.push(u8::from(step.active[n]));
            }
        }
        write_out(py, &obs, &o, "obs")?;
        write_out(py, &rewards, &r, "rewards")?;
        write_out(py, &active, &a, "active")?;
        write_out(py, &done, &d, "done")
    }

    /// Copies whether each slot's CAV is through the junction (uint8 `n · cavs`).
    fn read_through(&self, py: Python<'_>, through: PyBuffer<u8>) -> PyResult<()> {
        let t: Vec<u8> = self
            .envs
            .iter()
            .flat_map(|env| {
                (0..self.cavs).map(move |n| u8::from(env.cav_state(n).is_some_and(|s| s.through)))
            })
            .collect();
        write_out(py, &through, &t, "through")
    }

    /// Copies the attention tokens of every slot's last observation (`Observation::tokens`,
    /// what the policy's attention branch reads): `ego` float32 `n · cavs · EGO_DIM`, `veh`
    /// float32 `n · cavs · K_VEH · VEH_DIM`, `ped` float32 `n · cavs · P_PED · PED_DIM`, `mask`
    /// uint8 `n · cavs · N_TOKENS` (1 for a present token).
    fn read_tokens(
        &self,
        py: Python<'_>,
        ego: PyBuffer<f32>,
        veh: PyBuffer<f32>,
        ped: PyBuffer<f32>,
        mask: PyBuffer<u8>,
    ) -> PyResult<()> {
        let slots = self.envs.len() * self.cavs;
        let mut e = Vec::with_capacity(slots * obs::EGO_DIM);
        let mut v = Vec::with_capacity(slots * obs::K_VEH * obs::VEH_DIM);
        let mut p = Vec::with_capacity(slots * obs::P_PED * obs::PED_DIM);
        let mut m = Vec::with_capacity(slots * obs::N_TOKENS);
        for step in self.steps() {
            for (o, &live) in step.obs.iter().zip(&step.active).take(self.cavs) {
                let t = o.tokens();
                e.extend_from_slice(&t.ego);
                t.veh.iter().for_each(|x| v.extend_from_slice(x));
                t.ped.iter().for_each(|x| p.extend_from_slice(x));
                // An inactive slot (a zero observation) has no tokens, not even the ego token.
                m.extend(t.mask.iter().map(|&x| u8::from(x && live)));
            }
        }
        write_out(py, &ego, &e, "ego")?;
        write_out(py, &veh, &v, "veh")?;
        write_out(py, &ped, &p, "ped")?;
        write_out(py, &mask, &m, "mask")
    }

    /// Environment `e`'s episode outcome (`success`, `collision`, `off_road`, `timeout`) on the
    /// step it ended, else `None`.
    fn outcome(&self, e: usize) -> PyResult<Option<&'static str>> {
        Ok(self.env(e)?.last().info.outcome.map(|o| o.name()))
    }

    /// Environment `e`'s simulated time, s.
    fn time(&self, e: usize) -> PyResult<f64> {
        Ok(self.env(e)?.last().info.t)
    }

    /// Environment `e`'s road users now: `(vehicles, pedestrians)` on the map, CAVs included.
    fn road_users(&self, e: usize) -> PyResult<(usize, usize)> {
        let w = self.env(e)?.world();
        Ok((w.vehicles.len(), w.peds.len()))
    }

    /// Environment `e`'s CAV slots as tuples `(role, on_map, through, collided_with,
    /// collided_cav, off_road, out_of_time)`: role `left` / `straight` / `right`; the other
    /// party's kind (`cav`, `car`, `truck`, `bicycle`, `pedestrian`) and CAV slot when this CAV
    /// is in the episode's collision, else `None`.
    #[allow(clippy::type_complexity)]
    fn cav_states(
        &self,
        e: usize,
    ) -> PyResult<
        Vec<(
            &'static str,
            bool,
            bool,
            Option<&'static str>,
            Option<usize>,
            bool,
            bool,
        )>,
    > {
        let env = self.env(e)?;
        Ok((0..self.cavs)
            .filter_map(|n| env.cav_state(n))
            .map(|s| {
                (
                    s.role.name(),
                    s.on_map,
                    s.through,
                    s.collided_with.map(|p| kind_name(p.kind)),
                    s.collided_with.and_then(|p| p.cav),
                    s.off_road,
                    s.out_of_time,
                )
            })
            .collect())
    }
}

/// The native module: [`Envs`] and the observation layout's constants.
#[pymodule]
fn _hil_sim(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Envs>()?;
    m.add("OBS_DIM", obs::OBS_DIM)?;
    m.add("CORE_DIM", obs::CORE_DIM)?;
    m.add("EGO_DIM", obs::EGO_DIM)?;
    m.add("K_VEH", obs::K_VEH)?;
    m.add("VEH_DIM", obs::VEH_DIM)?;
    m.add("P_PED", obs::P_PED)?;
    m.add("PED_DIM", obs::PED_DIM)?;
    m.add("N_TOKENS", obs::N_TOKENS)?;
    m.add("CLIP", obs::CLIP)?;
    m.add("LAYOUT_VERSION", obs::LAYOUT_VERSION)?;
    m.add("LAYOUT_HASH", obs::LAYOUT_HASH)?;
    m.add("LAYOUT_DESCRIPTION", obs::LAYOUT_DESCRIPTION)?;
    m.add("ACTION_LOW", runtime::policy::ACTION_LOW.to_vec())?;
    m.add("ACTION_HIGH", runtime::policy::ACTION_HIGH.to_vec())?;
    m.add("MAX_CAVS", runtime::wire::MAX_CAVS)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
