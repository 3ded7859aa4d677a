//! The few 3-vector operations the rasteriser needs, in `f32` because images need no more.

pub(crate) type Vec3 = [f32; 3];

pub(crate) fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub(crate) fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn scale(a: Vec3, s: f32) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

pub(crate) fn dot(a: Vec3, b: Vec3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(crate) fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

pub(crate) fn length(a: Vec3) -> f32 {
    dot(a, a).sqrt()
}

/// `a` scaled to unit length, or `None` when it is (nearly) zero and has no direction.
pub(crate) fn normalize(a: Vec3) -> Option<Vec3> {
    let l = length(a);
    (l > 1e-12).then(|| scale(a, 1.0 / l))
}

/// Linear interpolation `a + (b - a) * t`.
pub(crate) fn lerp(a: Vec3, b: Vec3, t: f32) -> Vec3 {
    add(a, scale(sub(b, a), t))
}

/// `v.floor()` as an integer (saturating), without the libm call that `f32::floor` is on
/// baseline x86-64.
pub(crate) fn floor_i32(v: f32) -> i32 {
    let truncated = v as i32;
    truncated.saturating_sub(i32::from(v < truncated as f32))
}

/// `v.ceil()` as an integer (saturating), see [`floor_i32`].
pub(crate) fn ceil_i32(v: f32) -> i32 {
    let truncated = v as i32;
    truncated.saturating_add(i32::from(v > truncated as f32))
}

/// 1.5 * 2^23: a float of magnitude below 2^22 plus this is rounded to an integer (ties to even)
/// that sits in the low mantissa bits, which is much cheaper than a saturating `as` cast.
const ROUNDING_MAGIC: f32 = 12_582_912.0;

/// Whether `v.floor()` is odd, for |v| < 2^22 (beyond that the answer is arbitrary but fixed).
pub(crate) fn floor_is_odd(v: f32) -> bool {
    (v - 0.5 + ROUNDING_MAGIC).to_bits() & 1 == 1
}

/// `v` rounded to the nearest byte value, saturating at 0 and 255.
pub(crate) fn round_to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 255.0) + ROUNDING_MAGIC).to_bits() as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rounding_tricks_match_plain_arithmetic() {
        for v in [
            -3.7f32, -1.0001, -0.3, 0.2, 0.9999, 1.5, 2.3, 1000.25, -4095.5,
        ] {
            assert_eq!(floor_is_odd(v), v.floor() as i64 % 2 != 0, "{v}");
        }
        for (v, byte) in [
            (-3.0f32, 0u8),
            (0.4, 0),
            (0.6, 1),
            (127.49, 127),
            (254.6, 255),
            (900.0, 255),
        ] {
            assert_eq!(round_to_u8(v), byte, "{v}");
        }
    }

    #[test]
    fn integer_floor_and_ceil_match_the_float_ones() {
        for v in [
            -2.5f32,
            -2.0,
            -0.3,
            0.0,
            0.3,
            1.0,
            1.7,
            1e9,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ] {
            assert_eq!(floor_i32(v), v.floor() as i32, "{v}");
            assert_eq!(ceil_i32(v), v.ceil() as i32, "{v}");
        }
    }
}
