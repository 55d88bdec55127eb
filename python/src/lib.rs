//! `saferl_envs._native`: saferl's environments for Python. One environment
//! ([`Env`]) and N copies stepped in one call ([`VecEnv`]), numpy in and
//! out; the Gymnasium classes around them are Python (`saferl_envs/`).
//!
//! Bad input is a Python exception naming what was wrong (an unknown task,
//! an action of the wrong shape, a non-finite action), never a crash; a
//! Rust panic inside an environment surfaces as pyo3's `PanicException`.

use std::sync::{Mutex, MutexGuard};

use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use saferl_envs::EnvSpec;

/// Every registered task: (name, summary).
#[pyfunction]
fn registry() -> Vec<(&'static str, &'static str)> {
    saferl_envs::REGISTRY
        .iter()
        .map(|e| (e.name, e.summary))
        .collect()
}

/// A bound of the spec as a new numpy array.
fn bounds<'py>(py: Python<'py>, v: &[f32]) -> Bound<'py, PyArray1<f32>> {
    v.to_vec().into_pyarray(py)
}

fn locked<T>(m: &Mutex<T>) -> PyResult<MutexGuard<'_, T>> {
    m.lock()
        .map_err(|_| PyRuntimeError::new_err("the environment panicked earlier; make a new one"))
}

/// Check a flat action buffer: `copies` actions of `act_dim` finite numbers.
fn check_actions(spec: &EnvSpec, actions: &[f32], copies: usize) -> PyResult<()> {
    let want = spec.act_dim * copies;
    if actions.len() != want {
        return Err(PyValueError::new_err(format!(
            "{} takes {} action values per copy ({} copies: {want} in all), got {}",
            spec.name,
            spec.act_dim,
            copies,
            actions.len()
        )));
    }
    if let Some(i) = actions.iter().position(|a| !a.is_finite()) {
        return Err(PyValueError::new_err(format!(
            "{}: action value {i} is {} (actions must be finite)",
            spec.name, actions[i]
        )));
    }
    Ok(())
}

fn picture(
    py: Python<'_>,
    scene: Option<saferl_envs::scene::Scene>,
    name: &str,
    width: u32,
    height: u32,
) -> PyResult<Py<PyArray3<u8>>> {
    let scene = scene.ok_or_else(|| PyValueError::new_err(format!("{name} cannot be drawn")))?;
    let pixels = scene
        .rasterize(width, height)
        .map_err(PyValueError::new_err)?;
    let array = Array3::from_shape_vec((height as usize, width as usize, 3), pixels)
        .expect("rasterize gives height x width x 3 bytes");
    Ok(array.into_pyarray(py).unbind())
}

/// One environment by registered name.
#[pyclass(module = "saferl_envs._native")]
struct Env {
    env: Mutex<Box<dyn saferl_envs::Env>>,
    spec: EnvSpec,
}

#[pymethods]
impl Env {
    #[new]
    fn new(name: &str) -> PyResult<Self> {
        let env = saferl_envs::make(name).map_err(PyValueError::new_err)?;
        let spec = env.spec().clone();
        Ok(Env {
            env: Mutex::new(env),
            spec,
        })
    }

    #[getter]
    fn name(&self) -> &str {
        &self.spec.name
    }
    #[getter]
    fn obs_dim(&self) -> usize {
        self.spec.obs_dim
    }
    #[getter]
    fn act_dim(&self) -> usize {
        self.spec.act_dim
    }
    #[getter]
    fn obs_low<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        bounds(py, &self.spec.obs_low)
    }
    #[getter]
    fn obs_high<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        bounds(py, &self.spec.obs_high)
    }
    #[getter]
    fn act_low<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        bounds(py, &self.spec.act_low)
    }
    #[getter]
    fn act_high<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        bounds(py, &self.spec.act_high)
    }
    /// The episode step limit (the environment truncates there itself).
    #[getter]
    fn horizon(&self) -> usize {
        self.spec.horizon
    }
    #[getter]
    fn has_cost(&self) -> bool {
        self.spec.has_cost
    }
    /// Simulated seconds a step takes, `None` for a task without a clock.
    #[getter]
    fn control_dt(&self) -> PyResult<Option<f32>> {
        Ok(locked(&self.env)?.control_dt())
    }

    /// Start an episode: a seed reseeds the environment's generator, `None`
    /// goes on with it. Returns the first observation.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seed: Option<u64>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let mut obs = vec![0.0f32; self.spec.obs_dim];
        locked(&self.env)?.reset(seed, &mut obs);
        Ok(obs.into_pyarray(py))
    }

    /// One step with an action in the bounds (float32, clipped there).
    /// Returns (observation, reward, cost, terminated, truncated).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f32>,
    ) -> PyResult<(Bound<'py, PyArray1<f32>>, f32, f32, bool, bool)> {
        let action = action.as_slice()?;
        check_actions(&self.spec, action, 1)?;
        let mut obs = vec![0.0f32; self.spec.obs_dim];
        let s = locked(&self.env)?.step(action, &mut obs);
        Ok((
            obs.into_pyarray(py),
            s.reward,
            s.cost,
            s.terminated,
            s.truncated,
        ))
    }

    /// The current state as `height` x `width` x 3 RGB bytes.
    #[pyo3(signature = (width=480, height=360))]
    fn render(&self, py: Python<'_>, width: u32, height: u32) -> PyResult<Py<PyArray3<u8>>> {
        let scene = locked(&self.env)?.scene();
        picture(py, scene, &self.spec.name, width, height)
    }
}

/// N copies of one environment, stepped in one call with the GIL released.
/// Copies reset themselves when an episode ends (Gymnasium's same-step
/// autoreset): the returned observation is the new episode's first, the
/// episode's last comes back as `final_obs`. Episode k of seed s starts from
/// a seed keyed by (s, k), so a vector's trajectory depends on its seed alone.
#[pyclass(module = "saferl_envs._native")]
struct VecEnv {
    envs: Mutex<saferl_envs::VecEnv>,
    spec: EnvSpec,
    copies: usize,
}

/// What one vectorised step gives Python: observations, rewards, costs,
/// terminated, truncated, final observations.
type VecStepArrays = (
    Py<PyArray2<f32>>,
    Py<PyArray1<f32>>,
    Py<PyArray1<f32>>,
    Py<PyArray1<bool>>,
    Py<PyArray1<bool>>,
    Py<PyArray2<f32>>,
);

#[pymethods]
impl VecEnv {
    #[new]
    fn new(name: &str, copies: usize, seed: u64) -> PyResult<Self> {
        let envs = saferl_envs::VecEnv::new(name, copies, seed).map_err(PyValueError::new_err)?;
        let spec = envs.spec().clone();
        Ok(VecEnv {
            envs: Mutex::new(envs),
            spec,
            copies,
        })
    }

    #[getter]
    fn name(&self) -> &str {
        &self.spec.name
    }
    #[getter]
    fn copies(&self) -> usize {
        self.copies
    }

    /// Every copy into a new episode: with a seed, episodes 0..N of that
    /// seed; without, the next fresh ones. Returns the observations (N x obs_dim).
    #[pyo3(signature = (seed=None))]
    fn reset(&self, py: Python<'_>, seed: Option<u64>) -> PyResult<Py<PyArray2<f32>>> {
        let mut envs = locked(&self.envs)?;
        match seed {
            Some(seed) => envs.reseed(seed),
            None => envs.restart(),
        }
        Ok(self.rows(py, envs.obs().to_vec()))
    }

    /// One step of every copy with actions (N x act_dim float32, in the bounds).
    fn step(&self, py: Python<'_>, actions: PyReadonlyArray2<'_, f32>) -> PyResult<VecStepArrays> {
        // A copy: the GIL is released while stepping, and Python may write
        // to its array meanwhile.
        let actions = actions.as_slice()?.to_vec();
        check_actions(&self.spec, &actions, self.copies)?;
        let (obs, final_obs, rewards, costs, terminated, truncated) = py.detach(|| {
            let mut envs = locked(&self.envs)?;
            let results = envs.step(&actions);
            let rewards: Vec<f32> = results.iter().map(|r| r.step.reward).collect();
            let costs: Vec<f32> = results.iter().map(|r| r.step.cost).collect();
            let terminated: Vec<bool> = results.iter().map(|r| r.step.terminated).collect();
            let truncated: Vec<bool> = results.iter().map(|r| r.step.truncated).collect();
            PyResult::Ok((
                envs.obs().to_vec(),
                envs.next_obs().to_vec(),
                rewards,
                costs,
                terminated,
                truncated,
            ))
        })?;
        Ok((
            self.rows(py, obs),
            rewards.into_pyarray(py).unbind(),
            costs.into_pyarray(py).unbind(),
            terminated.into_pyarray(py).unbind(),
            truncated.into_pyarray(py).unbind(),
            self.rows(py, final_obs),
        ))
    }

    /// Copy `i`'s current state as `height` x `width` x 3 RGB bytes.
    #[pyo3(signature = (i=0, width=480, height=360))]
    fn render(
        &self,
        py: Python<'_>,
        i: usize,
        width: u32,
        height: u32,
    ) -> PyResult<Py<PyArray3<u8>>> {
        if i >= self.copies {
            return Err(PyValueError::new_err(format!(
                "copy {i} of {} copies (0 to {})",
                self.copies,
                self.copies - 1
            )));
        }
        let scene = locked(&self.envs)?.env(i).scene();
        picture(py, scene, &self.spec.name, width, height)
    }
}

impl VecEnv {
    /// One observation a row, the buffer moved into numpy without a copy.
    fn rows(&self, py: Python<'_>, flat: Vec<f32>) -> Py<PyArray2<f32>> {
        Array2::from_shape_vec((self.copies, self.spec.obs_dim), flat)
            .expect("one observation per copy")
            .into_pyarray(py)
            .unbind()
    }
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(registry, m)?)?;
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    Ok(())
}
