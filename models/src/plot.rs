//! Small PNG figures for training reports: the gate's confusion matrix (the paper's fig. 6) and
//! expert utilisation (fig. 7). Numbers are drawn with a built-in 3x5 digit font.

use image::{Rgb, RgbImage};

const DIGITS: [[u8; 5]; 10] = [
    [0b111, 0b101, 0b101, 0b101, 0b111],
    [0b010, 0b110, 0b010, 0b010, 0b111],
    [0b111, 0b001, 0b111, 0b100, 0b111],
    [0b111, 0b001, 0b111, 0b001, 0b111],
    [0b101, 0b101, 0b111, 0b001, 0b001],
    [0b111, 0b100, 0b111, 0b001, 0b111],
    [0b111, 0b100, 0b111, 0b101, 0b111],
    [0b111, 0b001, 0b001, 0b001, 0b001],
    [0b111, 0b101, 0b111, 0b101, 0b111],
    [0b111, 0b101, 0b111, 0b001, 0b111],
];

fn fill(img: &mut RgbImage, x0: u32, y0: u32, w: u32, h: u32, colour: [u8; 3]) {
    for y in y0..(y0 + h).min(img.height()) {
        for x in x0..(x0 + w).min(img.width()) {
            img.put_pixel(x, y, Rgb(colour));
        }
    }
}

/// Draws a non-negative integer with its top-left corner at (x, y), `scale` pixels per font pixel.
fn number(img: &mut RgbImage, value: u32, x: u32, y: u32, scale: u32, colour: [u8; 3]) {
    for (i, ch) in value.to_string().bytes().enumerate() {
        let glyph = DIGITS[usize::from(ch - b'0')];
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..3u32 {
                if bits & (0b100 >> col) != 0 {
                    fill(
                        img,
                        x + i as u32 * 4 * scale + col * scale,
                        y + row as u32 * scale,
                        scale,
                        scale,
                        colour,
                    );
                }
            }
        }
    }
}

/// Row-normalised confusion matrix (rows: true phase, columns: predicted), percentages in cells.
pub fn confusion_png(matrix: &[[u64; 5]; 5]) -> RgbImage {
    let cell = 48;
    let mut img = RgbImage::from_pixel(cell * 5 + 8, cell * 5 + 8, Rgb([255, 255, 255]));
    for (r, row) in matrix.iter().enumerate() {
        let total: u64 = row.iter().sum();
        for (c, count) in row.iter().enumerate() {
            let share = if total == 0 {
                0.0
            } else {
                *count as f64 / total as f64
            };
            let shade = (255.0 - share * 200.0) as u8;
            let (x, y) = (4 + c as u32 * cell, 4 + r as u32 * cell);
            fill(&mut img, x, y, cell - 2, cell - 2, [shade, shade, 255]);
            let text = if share > 0.6 {
                [255, 255, 255]
            } else {
                [20, 20, 60]
            };
            number(
                &mut img,
                (share * 100.0).round() as u32,
                x + 8,
                y + 16,
                3,
                text,
            );
        }
    }
    img
}

/// One bar per expert: the share of chunk steps routed to it, with the share in percent above.
pub fn utilisation_png(shares: &[f64; 5]) -> RgbImage {
    let (bar, gap, height) = (40u32, 16u32, 200u32);
    let mut img = RgbImage::from_pixel(5 * (bar + gap) + gap, height + 40, Rgb([255, 255, 255]));
    for (i, share) in shares.iter().enumerate() {
        let h = (share.clamp(0.0, 1.0) * f64::from(height)) as u32;
        let x = gap + i as u32 * (bar + gap);
        fill(&mut img, x, 30 + height - h, bar, h.max(1), [70, 110, 200]);
        number(
            &mut img,
            (share * 100.0).round() as u32,
            x + 4,
            30 + height - h - 18,
            3,
            [20, 20, 60],
        );
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_have_the_expected_layout() {
        let mut m = [[0u64; 5]; 5];
        m[0][0] = 9;
        m[0][1] = 1;
        let img = confusion_png(&m);
        assert_eq!(img.dimensions(), (248, 248));
        // A 90 % cell is dark, an empty one is white-blue.
        assert!(img.get_pixel(6, 6)[0] < 100);
        assert_eq!(img.get_pixel(4 + 48 * 2 + 2, 6)[0], 255);
        let bars = utilisation_png(&[0.5, 0.1, 0.1, 0.2, 0.1]);
        assert_eq!(bars.height(), 240);
    }
}
