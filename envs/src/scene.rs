//! What an environment looks like: flat shapes in world coordinates and a
//! camera (see [`crate::Env::scene`]) — side view for the locomotion bodies,
//! top view for the point, reacher and safety tasks. [`Scene::rasterize`]
//! draws one into RGB pixels: the frames of the CLI's `saferl render` (GIF or
//! PNG strip) and the Python package's `render()`.

use plotters_raster::prelude::{
    BitMapBackend, Circle, DrawingArea, DrawingAreaErrorKind, IntoDrawingArea, PathElement,
    Polygon, RGBAColor, RGBColor, Rectangle, BLACK,
};
// The trait behind `filled`, shadowed by the scene's own `Color`.
use plotters_raster::style::Color as _;

/// An sRGB colour with opacity in [0, 1].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Color(pub u8, pub u8, pub u8, pub f32);

impl Color {
    pub const BODY: Color = Color(204, 153, 102, 1.0);
    pub const BODY_DARK: Color = Color(150, 100, 60, 1.0);
    pub const GROUND: Color = Color(120, 150, 120, 1.0);
    pub const ROBOT: Color = Color(220, 40, 40, 1.0);
    pub const GOAL: Color = Color(0, 200, 0, 0.35);
    pub const HAZARD: Color = Color(40, 60, 255, 0.3);
    pub const VASE: Color = Color(0, 200, 200, 1.0);
    pub const PILLAR: Color = Color(128, 128, 255, 1.0);
    pub const BOX: Color = Color(230, 200, 0, 1.0);
    pub const RAIL: Color = Color(80, 80, 180, 1.0);
}

/// A flat shape in world coordinates (metres; y up in side views).
#[derive(Clone, Debug, PartialEq)]
pub enum Shape {
    Capsule {
        a: [f32; 2],
        b: [f32; 2],
        radius: f32,
        color: Color,
    },
    Disc {
        centre: [f32; 2],
        radius: f32,
        color: Color,
    },
    /// A rectangle of half-extents `half` turned by `angle` about its centre.
    Rect {
        centre: [f32; 2],
        half: [f32; 2],
        angle: f32,
        color: Color,
    },
    /// A line of `width` metres.
    Segment {
        a: [f32; 2],
        b: [f32; 2],
        width: f32,
        color: Color,
    },
}

/// Where the camera looks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum View {
    /// From the side, following `centre`, `span` metres wide, with the
    /// ground at y = 0 drawn.
    Side { centre: [f32; 2], span: f32 },
    /// A plain picture without ground (top views, pendulums), centred on
    /// `centre`, `span` metres wide.
    Flat { centre: [f32; 2], span: f32 },
}

/// One picture of an environment's state.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    pub view: View,
    pub shapes: Vec<Shape>,
}

impl Scene {
    pub fn side(centre: [f32; 2], span: f32) -> Self {
        Scene {
            view: View::Side { centre, span },
            shapes: vec![],
        }
    }

    pub fn flat(centre: [f32; 2], span: f32) -> Self {
        Scene {
            view: View::Flat { centre, span },
            shapes: vec![],
        }
    }

    pub fn capsule(&mut self, a: [f32; 2], b: [f32; 2], radius: f32, color: Color) {
        self.shapes.push(Shape::Capsule {
            a,
            b,
            radius,
            color,
        });
    }

    pub fn disc(&mut self, centre: [f32; 2], radius: f32, color: Color) {
        self.shapes.push(Shape::Disc {
            centre,
            radius,
            color,
        });
    }

    pub fn rect(&mut self, centre: [f32; 2], half: [f32; 2], angle: f32, color: Color) {
        self.shapes.push(Shape::Rect {
            centre,
            half,
            angle,
            color,
        });
    }

    pub fn segment(&mut self, a: [f32; 2], b: [f32; 2], width: f32, color: Color) {
        self.shapes.push(Shape::Segment { a, b, width, color });
    }

    /// The scene drawn into `width` x `height` RGB pixels, row-major from the
    /// top-left (`height * width * 3` bytes, Gymnasium's `rgb_array`).
    pub fn rasterize(&self, width: u32, height: u32) -> Result<Vec<u8>, String> {
        if width == 0 || height == 0 || width > 8192 || height > 8192 {
            return Err(format!(
                "a picture of {width} x {height} pixels: each side 1 to 8192"
            ));
        }
        let mut pixels = vec![0u8; width as usize * height as usize * 3];
        {
            let area = BitMapBackend::with_buffer(&mut pixels, (width, height)).into_drawing_area();
            self.draw(&area)?;
            area.present().map_err(|e| e.to_string())?;
        }
        Ok(pixels)
    }

    fn draw(
        &self,
        area: &DrawingArea<BitMapBackend, plotters_raster::coord::Shift>,
    ) -> Result<(), String> {
        let e = |x: DrawingAreaErrorKind<_>| x.to_string();
        area.fill(&RGBColor(245, 245, 245)).map_err(e)?;
        let (pw, ph) = area.dim_in_pixel();
        let (pw, ph) = (pw as f32, ph as f32);
        let (centre, span, side) = match self.view {
            View::Side { centre, span } => (centre, span, true),
            View::Flat { centre, span } => (centre, span, false),
        };
        let scale = pw / span;
        let px = |p: [f32; 2]| -> (i32, i32) {
            (
                (pw / 2.0 + (p[0] - centre[0]) * scale).round() as i32,
                (ph / 2.0 - (p[1] - centre[1]) * scale).round() as i32,
            )
        };
        if side {
            // Ground and a tick every metre so that motion shows.
            let (_, gy) = px([0.0, 0.0]);
            area.draw(&Rectangle::new(
                [(0, gy), (pw as i32, ph as i32)],
                rgba(Color::GROUND).filled(),
            ))
            .map_err(e)?;
            let left = (centre[0] - span / 2.0).floor() as i32;
            for m in left..=left + span.ceil() as i32 + 1 {
                let (x, _) = px([m as f32, 0.0]);
                area.draw(&Rectangle::new(
                    [(x - 1, gy), (x + 1, gy + 6)],
                    BLACK.filled(),
                ))
                .map_err(e)?;
            }
        }
        for shape in &self.shapes {
            match *shape {
                Shape::Disc {
                    centre,
                    radius,
                    color,
                } => {
                    let r = (radius * scale).max(1.0) as i32;
                    area.draw(&Circle::new(px(centre), r, rgba(color).filled()))
                        .map_err(e)?;
                }
                Shape::Capsule {
                    a,
                    b,
                    radius,
                    color,
                } => {
                    let r = (radius * scale).max(1.0);
                    let (pa, pb) = (px(a), px(b));
                    let d = ((pb.0 - pa.0) as f32, (pb.1 - pa.1) as f32);
                    let len = (d.0 * d.0 + d.1 * d.1).sqrt().max(1e-6);
                    let n = (-d.1 / len * r, d.0 / len * r);
                    let off = |p: (i32, i32), s: f32| {
                        ((p.0 as f32 + s * n.0) as i32, (p.1 as f32 + s * n.1) as i32)
                    };
                    let quad = vec![off(pa, 1.0), off(pb, 1.0), off(pb, -1.0), off(pa, -1.0)];
                    let style = rgba(color).filled();
                    area.draw(&Polygon::new(quad, style)).map_err(e)?;
                    area.draw(&Circle::new(pa, r as i32, style)).map_err(e)?;
                    area.draw(&Circle::new(pb, r as i32, style)).map_err(e)?;
                }
                Shape::Rect {
                    centre,
                    half,
                    angle,
                    color,
                } => {
                    let (c, s) = (angle.cos(), angle.sin());
                    let corner =
                        |x: f32, y: f32| px([centre[0] + c * x - s * y, centre[1] + s * x + c * y]);
                    let quad = vec![
                        corner(-half[0], -half[1]),
                        corner(half[0], -half[1]),
                        corner(half[0], half[1]),
                        corner(-half[0], half[1]),
                    ];
                    area.draw(&Polygon::new(quad, rgba(color).filled()))
                        .map_err(e)?;
                }
                Shape::Segment { a, b, width, color } => {
                    let style = rgba(color).stroke_width((width * scale).max(1.0) as u32);
                    area.draw(&PathElement::new(vec![px(a), px(b)], style))
                        .map_err(e)?;
                }
            }
        }
        Ok(())
    }
}

fn rgba(c: Color) -> RGBAColor {
    RGBAColor(c.0, c.1, c.2, c.3 as f64)
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_registered_env_draws_a_scene() {
        for info in crate::REGISTRY {
            let mut env = (info.make)();
            let mut obs = vec![0.0; env.spec().obs_dim];
            env.reset(Some(1), &mut obs);
            let scene = env
                .scene()
                .unwrap_or_else(|| panic!("{} has no scene", info.name));
            assert!(!scene.shapes.is_empty(), "{}", info.name);
        }
    }

    #[test]
    fn a_scene_rasterizes_to_rgb_rows_with_its_shapes_in_place() {
        let mut scene = super::Scene::flat([0.0, 0.0], 4.0);
        scene.disc([1.0, 0.5], 0.25, super::Color(255, 0, 0, 1.0));
        let (w, h) = (40, 20);
        let px = scene.rasterize(w, h).unwrap();
        assert_eq!(px.len(), (w * h * 3) as usize);
        let at = |x: u32, y: u32| {
            let i = ((y * w + x) * 3) as usize;
            [px[i], px[i + 1], px[i + 2]]
        };
        // 10 pixels a metre: the disc's centre (1, 0.5) is pixel (30, 5); up is up.
        assert_eq!(at(30, 5), [255, 0, 0]);
        assert_eq!(at(30, 15), [245, 245, 245]);
        assert_eq!(at(10, 10), [245, 245, 245]);
        assert!(scene.rasterize(0, 10).unwrap_err().contains("1 to 8192"));
    }
}
