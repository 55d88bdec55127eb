//! Pictures of an episode: an animated GIF, or a PNG strip of a few frames,
//! so that a person can see what an agent does.
//!
//! Environments describe their state as a [`Scene`]; [`render_episode`]
//! runs one episode with a policy and draws the scenes with plotters. Text
//! (environment, step, return, cost) is drawn when a DejaVu font is found;
//! without one the pictures come without text.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;
use saferl_core::rng::Rng;
use saferl_envs::scene::Scene;
use saferl_envs::{scale_action, Env};

/// How to render.
#[derive(Clone, Debug)]
pub struct RenderOptions {
    /// Seed of the episode's reset.
    pub seed: u64,
    /// Stop after this many steps (default: the environment's horizon).
    pub max_steps: Option<usize>,
    /// Size of one frame in pixels.
    pub width: u32,
    pub height: u32,
    /// Draw every n-th step (0: choose so that a GIF has at most 200 frames).
    pub frame_every: usize,
    /// Frames in a PNG strip (spread evenly over the episode).
    pub strip_frames: usize,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            seed: 0,
            max_steps: None,
            width: 480,
            height: 360,
            frame_every: 0,
            strip_frames: 8,
        }
    }
}

/// What [`render_episode`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderReport {
    pub path: PathBuf,
    pub steps: usize,
    pub frames: usize,
    pub episode_return: f64,
    pub episode_cost: f64,
    /// The episode ended by termination (not the time limit or `max_steps`).
    pub terminated: bool,
}

/// Run one episode of `env` with `policy` and write it to `out`: an animated
/// GIF if `out` ends in `.gif`, a PNG strip of `opts.strip_frames` frames if
/// it ends in `.png`.
///
/// `policy` maps an observation to an action in [-1, 1]^act_dim (the unit
/// box every saferl policy acts in); it is scaled to the environment's bounds
/// as [`saferl_envs::VecEnv`] does. Errors: an unknown extension, an environment
/// without a [`Scene`], a policy returning the wrong number of actions, or
/// the file not being writable.
pub fn render_episode(
    env: &mut dyn Env,
    policy: &mut dyn FnMut(&[f32]) -> Vec<f32>,
    out: &Path,
    opts: &RenderOptions,
) -> Result<RenderReport, String> {
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    let gif = match ext.as_deref() {
        Some("gif") => true,
        Some("png") => false,
        _ => return Err(format!("{}: write .gif or .png", out.display())),
    };
    let spec = env.spec().clone();
    let max_steps = opts.max_steps.unwrap_or(spec.horizon).max(1);
    let mut obs = vec![0.0; spec.obs_dim];
    let mut act = vec![0.0; spec.act_dim];
    env.reset(Some(opts.seed), &mut obs);
    if env.scene().is_none() {
        return Err(format!("{} has no rendering", spec.name));
    }

    // Run the episode, keeping every scene (cheap: a few dozen shapes each).
    let mut scenes = vec![(0usize, 0.0f64, 0.0f64, env.scene().expect("scene"))];
    let (mut ret, mut cost, mut terminated, mut steps) = (0.0f64, 0.0f64, false, 0);
    while steps < max_steps {
        let unit = policy(&obs);
        if unit.len() != spec.act_dim {
            return Err(format!(
                "the policy gave {} actions, {} takes {}",
                unit.len(),
                spec.name,
                spec.act_dim
            ));
        }
        scale_action(&unit, &spec.act_low, &spec.act_high, &mut act);
        let s = env.step(&act, &mut obs);
        steps += 1;
        ret += s.reward as f64;
        cost += s.cost as f64;
        scenes.push((steps, ret, cost, env.scene().expect("scene")));
        if s.terminated || s.truncated {
            terminated = s.terminated;
            break;
        }
    }

    let (w, h) = (opts.width.max(64), opts.height.max(64));
    let font = font_available();
    let picked: Vec<usize> = if gif {
        let every = if opts.frame_every > 0 {
            opts.frame_every
        } else {
            scenes.len().div_ceil(200).max(1)
        };
        let mut idx: Vec<usize> = (0..scenes.len()).step_by(every).collect();
        if idx.last() != Some(&(scenes.len() - 1)) {
            idx.push(scenes.len() - 1);
        }
        idx
    } else {
        let n = opts.strip_frames.clamp(1, scenes.len());
        (0..n)
            .map(|i| {
                if n == 1 {
                    scenes.len() - 1
                } else {
                    i * (scenes.len() - 1) / (n - 1)
                }
            })
            .collect()
    };
    let caption = |i: usize| {
        let (step, r, c, _) = &scenes[i];
        if spec.has_cost {
            format!("{}  step {step}  return {r:.1}  cost {c:.0}", spec.name)
        } else {
            format!("{}  step {step}  return {r:.1}", spec.name)
        }
    };
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", out.display());
    if gif {
        // Frame delay in milliseconds (plotters' unit), at least 20 ms: real
        // time where the task has a clock, 25 steps a second where not.
        let step_dt = env.control_dt().map_or(40.0, |dt| dt * 1000.0).round() as u32;
        let every = if picked.len() > 1 {
            (picked[1] - picked[0]) as u32
        } else {
            1
        };
        let root = BitMapBackend::gif(out, (w, h), (step_dt * every).clamp(20, 500))
            .map_err(|e| err(&e))?
            .into_drawing_area();
        for &i in &picked {
            draw_scene(&root, &scenes[i].3, font.then(|| caption(i)).as_deref())
                .map_err(|e| err(&e))?;
            root.present().map_err(|e| err(&e))?;
        }
    } else {
        let root = BitMapBackend::new(out, (w * picked.len() as u32, h)).into_drawing_area();
        let panels = root.split_evenly((1, picked.len()));
        for (panel, &i) in panels.iter().zip(&picked) {
            let label = font.then(|| {
                let (step, r, _, _) = &scenes[i];
                format!("step {step}  return {r:.1}")
            });
            draw_scene(panel, &scenes[i].3, label.as_deref()).map_err(|e| err(&e))?;
        }
        root.present().map_err(|e| err(&e))?;
    }
    Ok(RenderReport {
        path: out.to_path_buf(),
        steps,
        frames: picked.len(),
        episode_return: ret,
        episode_cost: cost,
        terminated,
    })
}

/// A policy acting uniformly at random in [-1, 1]^act_dim (for rendering
/// without a checkpoint).
pub fn random_policy(act_dim: usize, seed: u64) -> impl FnMut(&[f32]) -> Vec<f32> {
    let mut rng = Rng::derive(seed, 0x7E4D);
    move |_| (0..act_dim).map(|_| rng.uniform_f32(-1.0, 1.0)).collect()
}

/// Register a DejaVu font with plotters once; `false` if none is installed.
fn font_available() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        let candidates = [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
        ];
        candidates.iter().any(|p| {
            std::fs::read(p).ok().is_some_and(|bytes| {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            })
        })
    })
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// Draw one scene filling `area` (the environments' own rasterizer), with an
/// optional caption at the top.
fn draw_scene(area: &Area, scene: &Scene, caption: Option<&str>) -> Result<(), String> {
    let (w, h) = area.dim_in_pixel();
    let pixels = scene.rasterize(w, h)?;
    let picture = BitMapElement::<_>::with_owned_buffer((0, 0), (w, h), pixels)
        .ok_or("a picture of the wrong size")?;
    let e = |x: DrawingAreaErrorKind<_>| x.to_string();
    area.draw(&picture).map_err(e)?;
    if let Some(text) = caption {
        let style = TextStyle::from(("sans-serif", 16).into_font()).color(&BLACK);
        area.draw(&Text::new(text.to_string(), (6, 4), style))
            .map_err(e)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`render_episode`] for a registered environment by name.
    fn render_by_name(
        name: &str,
        policy: &mut dyn FnMut(&[f32]) -> Vec<f32>,
        out: &Path,
        opts: &RenderOptions,
    ) -> Result<RenderReport, String> {
        let mut env = saferl_envs::make(name)?;
        render_episode(env.as_mut(), policy, out, opts)
    }

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("saferl-render-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    #[test]
    fn writes_a_gif_and_a_png_strip() {
        let gif = tmp("hopper.gif");
        let mut policy = random_policy(3, 1);
        let opts = RenderOptions {
            max_steps: Some(30),
            width: 160,
            height: 120,
            ..Default::default()
        };
        let r = render_by_name("hopper", &mut policy, &gif, &opts).unwrap();
        assert_eq!(r.frames, r.steps + 1);
        let bytes = std::fs::read(&gif).unwrap();
        assert_eq!(&bytes[..6], b"GIF89a");

        let png = tmp("point-goal1.png");
        let mut zero = |_: &[f32]| vec![0.0f32; 2];
        let opts = RenderOptions {
            max_steps: Some(20),
            width: 120,
            height: 120,
            strip_frames: 4,
            ..Default::default()
        };
        let r = render_by_name("point-goal1", &mut zero, &png, &opts).unwrap();
        assert_eq!((r.frames, r.steps), (4, 20));
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        std::fs::remove_dir_all(png.parent().unwrap()).ok();
    }

    #[test]
    fn refuses_bad_extensions_and_wrong_action_sizes() {
        let mut policy = random_policy(1, 0);
        assert!(render_by_name(
            "pendulum",
            &mut policy,
            Path::new("x.bmp"),
            &RenderOptions::default()
        )
        .is_err());
        let out = tmp("bad.gif");
        let mut wrong = |_: &[f32]| vec![0.0f32; 5];
        let err =
            render_by_name("pendulum", &mut wrong, &out, &RenderOptions::default()).unwrap_err();
        assert!(err.contains("takes 1"), "{err}");
    }
}
