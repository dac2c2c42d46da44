//! The fixed world-to-pixel transform.
//!
//! World: x east, y north, metres, origin at the junction centre. Image: column right, row
//! down, pixels, origin at the top-left corner. The map is a similarity with no rotation:
//!
//! ```text
//! px = width / 2  + (x - centre.x) · scale
//! py = height / 2 - (y - centre.y) · scale
//! ```
//!
//! Pixel `(c, r)` covers `[c, c + 1) × [r, r + 1)`, so the world point `p` lands in pixel
//! `(floor(px), floor(py))`. With the defaults (`centre` = the junction centre, `scale` =
//! width / 200 m) the image spans the observation grid's reach, 100 m, either way along the
//! main road (the shield's sensing range, 200 m in the default scenarios, reaches past it).

use crate::world::geometry::Vec2;

/// Metres of main road across the default view: the paper's ±100 m observation grid.
pub(crate) const DEFAULT_SPAN: f64 = 200.0;

/// The mapping from world metres to frame pixels: centre, scale, north up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub(crate) width: u32,
    pub(crate) height: u32,
    /// The world point at the image centre, m.
    pub(crate) centre: Vec2,
    /// Pixels per metre.
    pub(crate) scale: f64,
}

impl View {
    /// The default view of a `width × height` frame.
    pub fn new(width: u32, height: u32) -> Self {
        Self { width, height, centre: Vec2::default(), scale: width as f64 / DEFAULT_SPAN }
    }

    /// Image coordinates (sub-pixel) of a world point.
    pub(crate) fn px(&self, p: Vec2) -> (f32, f32) {
        let x = self.width as f64 / 2.0 + (p.x - self.centre.x) * self.scale;
        let y = self.height as f64 / 2.0 - (p.y - self.centre.y) * self.scale;
        (x as f32, y as f32)
    }

    /// The pixel a world point falls in, if it is inside the frame.
    pub fn pixel(&self, p: Vec2) -> Option<(u32, u32)> {
        let (x, y) = self.px(p);
        let (c, r) = (x.floor(), y.floor());
        let inside = c >= 0.0 && r >= 0.0 && c < self.width as f32 && r < self.height as f32;
        inside.then_some((c as u32, r as u32))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centre_maps_to_the_middle_and_north_is_up() {
        let v = View::new(600, 400);
        assert_eq!(v.scale, 3.0);
        assert_eq!(v.px(Vec2::new(0.0, 0.0)), (300.0, 200.0));
        assert_eq!(v.px(Vec2::new(10.0, 10.0)), (330.0, 170.0));
        assert_eq!(v.pixel(Vec2::new(-100.0, 0.0)), Some((0, 200)));
        assert_eq!(v.pixel(Vec2::new(100.0, 0.0)), None, "the right edge is outside");
    }
}
