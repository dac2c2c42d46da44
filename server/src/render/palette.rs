//! The renderer's colours, and the fixed 256-colour palette GIF frames are quantised to.
//!
//! Colours are chosen to stay apart after quantisation: a pixel test can tell an ego from a
//! traffic car from a region in a GIF as well as in the RGB frame.

/// An sRGB colour with straight (not premultiplied) alpha.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rgba {
    pub(crate) r: u8,
    pub(crate) g: u8,
    pub(crate) b: u8,
    pub(crate) a: u8,
}

impl Rgba {
    pub(crate) const fn rgb(r: u8, g: u8, b: u8) -> Self {
        Self { r, g, b, a: 255 }
    }
    pub(crate) const fn alpha(self, a: u8) -> Self {
        Self { a, ..self }
    }
    /// The colour without its alpha, as written into an RGB frame.
    pub const fn to_rgb(self) -> [u8; 3] {
        [self.r, self.g, self.b]
    }
}

/// Background outside the road.
pub const GRASS: Rgba = Rgba::rgb(38, 58, 40);
/// Lanes.
pub const ASPHALT: Rgba = Rgba::rgb(64, 64, 70);
/// The junction box where the lanes cross.
pub const JUNCTION_BOX: Rgba = Rgba::rgb(80, 80, 88);
pub(crate) const EDGE: Rgba = Rgba::rgb(225, 225, 225);
pub(crate) const CENTRE_LINE: Rgba = Rgba::rgb(220, 190, 60);
pub(crate) const STOP_LINE: Rgba = Rgba::rgb(245, 245, 245);
/// Traffic at its true footprint.
pub const TRAFFIC: Rgba = Rgba::rgb(60, 130, 235);
/// The rear of a traffic vehicle whose brake lights are on.
pub const BRAKE_LIGHT: Rgba = Rgba::rgb(255, 40, 40);
/// Outline of what an ego's tracker believes (the estimated footprint).
pub(crate) const TRACK: Rgba = Rgba::rgb(255, 225, 60);
/// Ego footprints.
pub const EGO: Rgba = Rgba::rgb(235, 70, 215);
pub(crate) const EGO_PATH: Rgba = Rgba::rgb(120, 230, 240);
/// A go action the shield offers: its predicted regions.
pub const OFFERED: Rgba = Rgba::rgb(40, 220, 80);
/// A go action the shield masks.
pub const MASKED: Rgba = Rgba::rgb(240, 50, 40);
/// Wait (always offered while waiting) in the legend.
pub const WAIT: Rgba = Rgba::rgb(200, 200, 200);
/// A finished agent's legend, and anything not in play.
pub const INACTIVE: Rgba = Rgba::rgb(100, 100, 100);
/// Traffic's predicted regions (optional layer).
pub(crate) const TRAFFIC_REGION: Rgba = Rgba::rgb(255, 150, 30);

/// The named colours above, first in the GIF palette so they come out exactly.
pub(crate) const NAMED: [Rgba; 16] = [
    GRASS,
    ASPHALT,
    JUNCTION_BOX,
    EDGE,
    CENTRE_LINE,
    STOP_LINE,
    TRAFFIC,
    BRAKE_LIGHT,
    TRACK,
    EGO,
    EGO_PATH,
    OFFERED,
    MASKED,
    WAIT,
    INACTIVE,
    TRAFFIC_REGION,
];
/// Levels of each channel in the 6×6×6 colour cube (216 entries) for blends.
const CUBE: [u8; 6] = [0, 51, 102, 153, 204, 255];
/// Greys between the cube's levels (the rest of the 256 entries).
const GREYS: usize = 256 - NAMED.len() - 216;

fn grey(i: usize) -> u8 {
    ((i + 1) * 255 / (GREYS + 1)) as u8
}

/// The fixed GIF palette: the named colours, the 6×6×6 cube, then greys; 256 RGB triples.
pub fn gif_palette() -> Vec<u8> {
    let mut p = Vec::with_capacity(256 * 3);
    for c in NAMED {
        p.extend_from_slice(&c.to_rgb());
    }
    for r in CUBE {
        for g in CUBE {
            for b in CUBE {
                p.extend_from_slice(&[r, g, b]);
            }
        }
    }
    for i in 0..GREYS {
        let v = grey(i);
        p.extend_from_slice(&[v, v, v]);
    }
    p
}

fn cube_level(v: u8) -> usize {
    (v as usize * 5 + 127) / 255
}

fn dist2(a: [u8; 3], b: [u8; 3]) -> u32 {
    a.iter().zip(&b).map(|(&x, &y)| (x as i32 - y as i32).pow(2) as u32).sum()
}

/// Index into [`gif_palette`] of an entry near `c`: the nearest of the named colours, the
/// cube's nearest entry and the nearest grey (exact for every named colour).
pub fn quantise(c: [u8; 3]) -> u8 {
    let mut best = (u32::MAX, 0usize);
    for (i, n) in NAMED.iter().enumerate() {
        let d = dist2(c, n.to_rgb());
        if d < best.0 {
            best = (d, i);
        }
    }
    let [r, g, b] = c.map(cube_level);
    let d = dist2(c, [CUBE[r], CUBE[g], CUBE[b]]);
    if d < best.0 {
        best = (d, NAMED.len() + r * 36 + g * 6 + b);
    }
    let mean = (c[0] as usize + c[1] as usize + c[2] as usize) / 3;
    let gi = ((mean * (GREYS + 1) + 127) / 255).clamp(1, GREYS) - 1;
    let v = grey(gi);
    if dist2(c, [v, v, v]) < best.0 {
        best = (0, NAMED.len() + 216 + gi);
    }
    best.1 as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn named_colours_are_exact_and_blends_land_near() {
        let pal = gif_palette();
        assert_eq!(pal.len(), 256 * 3);
        let entry = |i: u8| [pal[3 * i as usize], pal[3 * i as usize + 1], pal[3 * i as usize + 2]];
        for c in NAMED {
            assert_eq!(entry(quantise(c.to_rgb())), c.to_rgb(), "{c:?}");
        }
        for c in [[0, 0, 0], [255, 255, 255], [120, 40, 200], [57, 61, 59], [250, 10, 130]] {
            let q = entry(quantise(c));
            assert!(dist2(c, q) <= 3 * 26 * 26, "{c:?} → {q:?}");
        }
    }
}
