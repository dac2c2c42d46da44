//! A pixmap seen through the [`View`]: shapes are given in world metres, widths of lines in
//! pixels (so a marking stays visible whatever the zoom).

use super::palette::Rgba;
use super::view::View;
use crate::world::footprint::Footprint;
use crate::world::geometry::Vec2;
use tiny_skia::{FillRule, Paint, Path, PathBuilder, Pixmap, Stroke, StrokeDash, Transform};

pub(crate) struct Canvas {
    pub(crate) pixmap: Pixmap,
    pub(crate) view: View,
}

fn paint(c: Rgba) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(c.r, c.g, c.b, c.a);
    p.anti_alias = true;
    p
}

impl Canvas {
    /// A canvas filled with `background`; None if a side is 0 or the frame is too large.
    pub(crate) fn new(view: View, background: Rgba) -> Option<Self> {
        let mut pixmap = Pixmap::new(view.width, view.height)?;
        pixmap.fill(tiny_skia::Color::from_rgba8(background.r, background.g, background.b, 255));
        Some(Self { pixmap, view })
    }

    /// A closed polygon through world points.
    fn polygon(&self, points: &[Vec2]) -> Option<Path> {
        let mut pb = PathBuilder::new();
        for (i, &p) in points.iter().enumerate() {
            let (x, y) = self.view.px(p);
            if i == 0 {
                pb.move_to(x, y);
            } else {
                pb.line_to(x, y);
            }
        }
        pb.close();
        pb.finish()
    }

    fn polyline(&self, points: &[Vec2]) -> Option<Path> {
        let mut pb = PathBuilder::new();
        for (i, &p) in points.iter().enumerate() {
            let (x, y) = self.view.px(p);
            if i == 0 {
                pb.move_to(x, y);
            } else {
                pb.line_to(x, y);
            }
        }
        pb.finish()
    }

    fn fill(&mut self, path: Option<Path>, c: Rgba) {
        if let Some(path) = path {
            self.pixmap.fill_path(&path, &paint(c), FillRule::Winding, Transform::identity(), None);
        }
    }

    fn stroke(&mut self, path: Option<Path>, c: Rgba, width: f32, dash: Option<[f32; 2]>) {
        if let Some(path) = path {
            let stroke = Stroke {
                width,
                dash: dash.and_then(|[on, off]| StrokeDash::new(vec![on, off], 0.0)),
                ..Stroke::default()
            };
            self.pixmap.stroke_path(&path, &paint(c), &stroke, Transform::identity(), None);
        }
    }

    /// An axis-aligned rectangle between two world corners.
    pub(crate) fn fill_box(&mut self, a: Vec2, b: Vec2, c: Rgba) {
        let pts = [a, Vec2::new(b.x, a.y), b, Vec2::new(a.x, b.y)];
        self.fill(self.polygon(&pts), c);
    }

    pub(crate) fn fill_footprint(&mut self, f: &Footprint, c: Rgba) {
        self.fill(self.polygon(&f.corners()), c);
    }

    pub(crate) fn stroke_footprint(&mut self, f: &Footprint, c: Rgba, width: f32) {
        self.stroke(self.polygon(&f.corners()), c, width, None);
    }

    /// The union of many footprints in one colour: overlaps are not painted twice, so a
    /// translucent region keeps one shade however many steps cover it.
    pub(crate) fn fill_union(&mut self, footprints: impl IntoIterator<Item = Footprint>, c: Rgba) {
        let mut pb = PathBuilder::new();
        for f in footprints {
            // Every rectangle wound the same way (the corners go counter-clockwise in the
            // world), so the non-zero rule fills their union.
            for (i, p) in f.corners().into_iter().enumerate() {
                let (x, y) = self.view.px(p);
                if i == 0 {
                    pb.move_to(x, y);
                } else {
                    pb.line_to(x, y);
                }
            }
            pb.close();
        }
        self.fill(pb.finish(), c);
    }

    /// A line through world points, `width` pixels wide, dashed `[on, off]` pixels if given.
    pub(crate) fn line(&mut self, points: &[Vec2], c: Rgba, width: f32, dash: Option<[f32; 2]>) {
        self.stroke(self.polyline(points), c, width, dash);
    }

    /// A filled square in pixel coordinates (the legend).
    pub(crate) fn pixel_square(&mut self, x: f32, y: f32, side: f32, c: Rgba) {
        if let Some(r) = tiny_skia::Rect::from_xywh(x, y, side, side) {
            let mut p = paint(c);
            p.anti_alias = false;
            self.pixmap.fill_rect(r, &p, Transform::identity(), None);
        }
    }

    /// The frame as RGB8, row-major. Every pixel is opaque (the background is), so the
    /// premultiplied RGBA of the pixmap is the plain colour.
    pub(crate) fn into_rgb(self) -> Vec<u8> {
        let data = self.pixmap.data();
        let mut rgb = Vec::with_capacity(data.len() / 4 * 3);
        for px in data.chunks_exact(4) {
            rgb.extend_from_slice(&px[..3]);
        }
        rgb
    }
}
