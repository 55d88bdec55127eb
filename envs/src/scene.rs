//! What an environment looks like: flat shapes in world coordinates and a
//! camera (see [`crate::Env::scene`]) — side view for the locomotion bodies,
//! top view for the point, reacher and safety tasks. Drawing them (GIF or PNG
//! strip) is the CLI's `saferl render`; this crate only describes.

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
}
