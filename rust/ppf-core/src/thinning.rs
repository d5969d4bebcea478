//! Hilditch thinning of binary edge maps to one-pixel-wide, 8-connected skeletons.
//!
//! This is Hilditch's sequential algorithm in the 8-connectivity form of Tamura's formulation.
//! The 3x3 neighbours of a pixel are numbered counter-clockwise from the east,
//! x1 = E, x2 = NE, x3 = N, x4 = NW, x5 = W, x6 = SW, x7 = S, x8 = SE (x9 = x1), and
//! x̄ = 1 − x. The 8-connectivity number is
//!
//! N_c^8 = Σ_{k ∈ {1, 3, 5, 7}} (x̄_k − x̄_k x̄_{k+1} x̄_{k+2}).
//!
//! The code copied in many textbooks and on the web evaluates the 4-connectivity number
//! (the same sum over x instead of x̄); it treats a diagonal neighbour as disconnected and eats
//! diagonal lines. With N_c^8 a diagonal line is already a skeleton and stays.
//!
//! Each pass visits the foreground pixels in raster order (top row first, left to right). A
//! pixel is marked for deletion when all of these hold, marked pixels still counting as
//! foreground until the pass ends:
//! 1. one of its 4-neighbours is background (it lies on the border of its shape);
//! 2. at least two of its 8 neighbours are foreground (it is no line end or isolated pixel);
//! 3. at least one neighbour is foreground and not marked (a 2 x 2 block is not erased whole);
//! 4. N_c^8 = 1 (removing it keeps its neighbours connected);
//! 5. N_c^8 stays 1 when any one marked neighbour is taken as background (a two-pixel-wide
//!    stroke loses one side, not both).
//!
//! Marked pixels are removed at the end of the pass; passes repeat until one removes nothing.
//! Pixels outside the image are background.
//!
//! Only pixels whose neighbourhood changed are visited again: those beside a pixel removed in
//! the previous pass, and those after (in raster order) a pixel marked in the current pass.
//! Any other pixel would see the same neighbourhood as when it was last kept, so the result is
//! exactly that of scanning every foreground pixel in every pass. The thinning is sequential
//! (it does not depend on a thread pool); [`blocks_above`], the network output's binarisation
//! before it, runs rows in parallel, each from its own cells.

use crate::error::{invalid, Result};
use rayon::prelude::*;

/// A pixel type of a binary image: `u8` (any non-zero value is foreground) or `bool`.
pub trait Binary: Copy {
    /// Whether the pixel belongs to the foreground.
    fn is_foreground(self) -> bool;
}

impl Binary for u8 {
    #[inline]
    fn is_foreground(self) -> bool {
        self != 0
    }
}

impl Binary for bool {
    #[inline]
    fn is_foreground(self) -> bool {
        self
    }
}

const BACKGROUND: u8 = 0;
const FOREGROUND: u8 = 1;
/// Bit 0 set: still foreground for rules 1–4; bit 1 set: marked.
const MARKED: u8 = 3;

/// Bits of the 4-neighbours x1, x3, x5, x7 in a neighbourhood mask (bit k-1 is x_k).
const FOUR_NEIGHBOURS: u8 = 0b0101_0101;

/// N_c^8 of every neighbourhood mask (bit k-1 set when x_k is foreground).
const CONNECTIVITY8: [u8; 256] = connectivity_table();

/// Per neighbourhood mask, whether rules 1, 2 and 4 hold (they do not depend on marks).
const CANDIDATE: [bool; 256] = candidate_table();

/// Per neighbourhood mask, the neighbours that may be marked under rule 5: bit k-1 is set when
/// N_c^8 stays 1 with x_k taken as background.
const MARK_SAFE: [u8; 256] = mark_safe_table();

const fn connectivity_table() -> [u8; 256] {
    let mut table = [0u8; 256];
    let mut mask = 0usize;
    while mask < 256 {
        let mut n = 0u8;
        let mut k = 0usize;
        while k < 8 {
            // x̄_k − x̄_k x̄_{k+1} x̄_{k+2}, 0-based k = 0, 2, 4, 6.
            let a = ((mask >> k) & 1 == 0) as u8;
            let b = ((mask >> ((k + 1) % 8)) & 1 == 0) as u8;
            let c = ((mask >> ((k + 2) % 8)) & 1 == 0) as u8;
            n += a - a * b * c;
            k += 2;
        }
        table[mask] = n;
        mask += 1;
    }
    table
}

const fn candidate_table() -> [bool; 256] {
    let mut table = [false; 256];
    let mut mask = 0usize;
    while mask < 256 {
        let m = mask as u8;
        table[mask] = m & FOUR_NEIGHBOURS != FOUR_NEIGHBOURS
            && m.count_ones() >= 2
            && CONNECTIVITY8[mask] == 1;
        mask += 1;
    }
    table
}

const fn mark_safe_table() -> [u8; 256] {
    let mut table = [0u8; 256];
    let mut mask = 0usize;
    while mask < 256 {
        let mut k = 0;
        while k < 8 {
            if CONNECTIVITY8[mask & !(1 << k)] == 1 {
                table[mask] |= 1 << k;
            }
            k += 1;
        }
        mask += 1;
    }
    table
}

/// Thins a binary image to one-pixel-wide, 8-connected skeletons with Hilditch's algorithm
/// (8-connectivity form; see the [module documentation](self) for the exact rules).
///
/// `image` is row-major, `width` pixels per row, `height` rows; non-zero (or `true`) pixels are
/// foreground and everything outside the image is background. The result has the same layout
/// with 1 for skeleton pixels and 0 elsewhere; it is a subset of the foreground, keeps isolated
/// pixels and line ends, keeps the number of 8-connected components, and thinning it again
/// changes nothing. Where a stroke is two pixels wide, the side met later in raster order
/// (bottom, or right) survives.
///
/// # Errors
/// [`CoreError::InvalidInput`](crate::CoreError::InvalidInput) naming `image` when its length is
/// not `width * height`.
///
/// # Example
/// ```
/// use ppf_core::thinning::hilditch;
/// // A 3-pixel-wide horizontal bar thins to its middle row.
/// let (w, h) = (9, 5);
/// let mut img = vec![0u8; w * h];
/// for y in 1..4 {
///     for x in 1..8 {
///         img[y * w + x] = 255;
///     }
/// }
/// let thin = hilditch(&img, w, h).unwrap();
/// for y in 0..h {
///     let row: usize = thin[y * w..(y + 1) * w].iter().map(|&v| v as usize).sum();
///     assert_eq!(row, if y == 2 { 5 } else { 0 });
/// }
/// // A diagonal line is a skeleton already and stays as it is.
/// let diag: Vec<bool> = (0..w * h).map(|i| i % w == i / w).collect();
/// let kept = hilditch(&diag, w, h).unwrap();
/// assert!(kept.iter().zip(&diag).all(|(&k, &d)| (k == 1) == d));
/// ```
pub fn hilditch<T: Binary>(image: &[T], width: usize, height: usize) -> Result<Vec<u8>> {
    if width.checked_mul(height) != Some(image.len()) {
        return Err(invalid(
            "image",
            format!(
                "expected {height} rows x {width} columns = {} pixels, got {}",
                width
                    .checked_mul(height)
                    .map_or_else(|| "too many".to_string(), |n| n.to_string()),
                image.len()
            ),
        ));
    }
    if image.is_empty() {
        return Ok(Vec::new());
    }
    // One pixel of background around the image: every neighbour index stays in range.
    let pw = width + 2;
    // Rounded up to whole bitmap words, so that the bitmap is built from whole 64-byte chunks.
    let mut px = vec![BACKGROUND; (pw * (height + 2)).next_multiple_of(64)];
    // Candidates of the current pass, one bit per padded pixel, visited in index order.
    let mut todo = vec![0u64; px.len() / 64];
    for (y, row) in image.chunks_exact(width).enumerate() {
        let base = (y + 1) * pw + 1;
        for (p, &v) in px[base..base + width].iter_mut().zip(row) {
            *p = v.is_foreground() as u8;
        }
    }
    for (word, chunk) in todo.iter_mut().zip(px.chunks_exact(64)) {
        *word = chunk
            .chunks_exact(8)
            .enumerate()
            .fold(0, |bits, (k, bytes)| bits | (low_bits(bytes) << (8 * k)));
    }
    let p = pw as isize;
    let neighbours: [isize; 8] = [1, 1 - p, -p, -p - 1, -1, p - 1, p, p + 1];
    // Neighbours that come later in raster order: E, SW, S, SE.
    let later = [1, pw - 1, pw, pw + 1];
    // Branch-free bookkeeping below: whether a pixel goes is data-dependent and unpredictable.
    // `marked` has room for every foreground pixel plus the slot written when none is marked.
    let foreground: usize = todo.iter().map(|w| w.count_ones() as usize).sum();
    let mut marked = vec![0usize; foreground + 1];
    loop {
        let mut n_marked = 0;
        for word in 0..todo.len() {
            // Reload the word each time: marking a pixel may queue the next one in this word.
            while todo[word] != 0 {
                let bit = todo[word].trailing_zeros() as usize;
                todo[word] &= todo[word] - 1;
                let i = word * 64 + bit;
                let mark = (px[i] == FOREGROUND) & deletable(&px, i, pw);
                // FOREGROUND becomes MARKED when `mark` holds.
                px[i] |= (mark as u8) * (MARKED & !FOREGROUND);
                marked[n_marked] = i;
                n_marked += mark as usize;
                for d in later {
                    let j = i + d;
                    todo[j / 64] |= ((mark & (px[j] == FOREGROUND)) as u64) << (j % 64);
                }
            }
        }
        if n_marked == 0 {
            break;
        }
        // `todo` is empty now; it becomes the next pass's list.
        for &i in &marked[..n_marked] {
            px[i] = BACKGROUND;
        }
        for &i in &marked[..n_marked] {
            for &d in &neighbours {
                let j = i.wrapping_add_signed(d);
                todo[j / 64] |= ((px[j] == FOREGROUND) as u64) << (j % 64);
            }
        }
    }
    let mut out = Vec::with_capacity(image.len());
    for y in 0..height {
        let base = (y + 1) * pw + 1;
        out.extend(
            px[base..base + width]
                .iter()
                .map(|&v| (v != BACKGROUND) as u8),
        );
    }
    Ok(out)
}

/// The binary edge map of a network output left as depth-to-space blocks: `blocks` holds
/// `block * block` planes of `rows x cols` cells (C-order), and plane `dy * block + dx` is the
/// pixel at offset `(dy, dx)` of each `block x block` cell (ONNX DepthToSpace, mode CRD; torch's
/// `pixel_shuffle`). Returns the top-left `height x width` pixels of the unshuffled map, 1 where
/// the value exceeds `threshold` (NaN never does), ready for [`hilditch`].
///
/// An edge network ends in a 1/4-resolution map with one plane per pixel of a 4 x 4 cell;
/// leaving the depth-to-space (and the sigmoid, a monotone map: threshold its inverse) to this
/// one pass spares onnxruntime a full-resolution transpose of floats.
///
/// ```
/// use ppf_core::thinning::blocks_above;
/// // Two 2 x 2 cells side by side: plane k is the pixel (k / 2, k % 2) of each cell.
/// let planes = [1.0, 0.0, /* (0, 0) */ 0.0, 0.0, /* (0, 1) */ 0.0, 0.0, /* (1, 0) */ 0.0, 1.0 /* (1, 1) */];
/// let map = blocks_above(&planes, 2, 1, 2, 0.5, 2, 3).unwrap();
/// assert_eq!(map, vec![1, 0, 0, /* second row */ 0, 0, 0]);
/// ```
pub fn blocks_above(
    blocks: &[f32],
    block: usize,
    rows: usize,
    cols: usize,
    threshold: f32,
    height: usize,
    width: usize,
) -> Result<Vec<u8>> {
    if block == 0 || block > 64 {
        return Err(invalid("block", format!("must lie in 1..=64, got {block}")));
    }
    let cells = rows.checked_mul(cols);
    if cells.and_then(|c| c.checked_mul(block * block)) != Some(blocks.len()) {
        return Err(invalid(
            "blocks",
            format!(
                "expected {} planes of {rows} x {cols} cells, got {} values",
                block * block,
                blocks.len()
            ),
        ));
    }
    // rows * block and cols * block cannot overflow: rows * cols * block^2 did not.
    if height > rows * block || width > cols * block {
        return Err(invalid(
            "height",
            format!(
                "the map of {height} x {width} pixels does not fit {rows} x {cols} cells of {block} px"
            ),
        ));
    }
    let plane = rows * cols;
    let mut out = vec![0u8; height * width];
    // Rows in parallel on the caller's pool (each row is written from its own planes' cells:
    // the same map whatever the thread count).
    out.par_chunks_exact_mut(width.max(1))
        .enumerate()
        .for_each(|(y, out_row)| {
            let (cell_row, dy) = (y / block, y % block);
            // The `block` planes of this pixel row, each read along its cell row.
            let sources: Vec<&[f32]> = (0..block)
                .map(|dx| {
                    let start = (dy * block + dx) * plane + cell_row * cols;
                    &blocks[start..start + cols]
                })
                .collect();
            for (cell, pixels) in out_row.chunks_mut(block).enumerate() {
                for (px, source) in pixels.iter_mut().zip(&sources) {
                    *px = (source[cell] > threshold) as u8;
                }
            }
        });
    Ok(out)
}

/// The lowest bit of each of 8 bytes, byte k to bit k.
#[inline]
fn low_bits(bytes: &[u8]) -> u64 {
    let b: [u8; 8] = bytes.try_into().expect("8 bytes");
    // Bit 0 of byte k lands on bit 56 + k of the product, and no two terms share a bit.
    (u64::from_le_bytes(b) & 0x0101_0101_0101_0101).wrapping_mul(0x0102_0408_1020_4080) >> 56
}

/// Whether the foreground pixel `i` of the padded image (row length `pw`) may be marked.
#[inline]
fn deletable(px: &[u8], i: usize, pw: usize) -> bool {
    let up = &px[i - pw - 1..i - pw + 2];
    let row = &px[i - 1..i + 2];
    let down = &px[i + pw - 1..i + pw + 2];
    // x1..x8 = E, NE, N, NW, W, SW, S, SE.
    let x = [
        row[2], up[2], up[1], up[0], row[0], down[0], down[1], down[2],
    ];
    let mut occupied = 0u8;
    let mut marked = 0u8;
    for (k, v) in x.into_iter().enumerate() {
        occupied |= (v & 1) << k;
        marked |= (v >> 1) << k;
    }
    // Rule 3: an unmarked foreground neighbour; rule 5: every marked neighbour is safe.
    CANDIDATE[occupied as usize]
        & (occupied & !marked != 0)
        & (marked & !MARK_SAFE[occupied as usize] == 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Image from rows of text: '#' is foreground.
    fn parse(rows: &[&str]) -> (Vec<u8>, usize, usize) {
        let w = rows[0].len();
        let img = rows
            .iter()
            .flat_map(|r| {
                assert_eq!(r.len(), w);
                r.bytes().map(|b| (b == b'#') as u8)
            })
            .collect();
        (img, w, rows.len())
    }

    fn render(img: &[u8], w: usize) -> String {
        img.chunks(w)
            .map(|r| {
                r.iter()
                    .map(|&v| if v != 0 { '#' } else { '.' })
                    .collect::<String>()
            })
            .collect::<Vec<_>>()
            .join("\n")
    }

    /// 8-connected components: a label per pixel (0 for background) and their count.
    fn components(img: &[u8], w: usize, h: usize) -> (Vec<usize>, usize) {
        let mut label = vec![0usize; img.len()];
        let mut n = 0;
        for start in 0..img.len() {
            if img[start] == 0 || label[start] != 0 {
                continue;
            }
            n += 1;
            label[start] = n;
            let mut stack = vec![start];
            while let Some(i) = stack.pop() {
                let (y, x) = ((i / w) as isize, (i % w) as isize);
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let (yy, xx) = (y + dy, x + dx);
                        if yy < 0 || xx < 0 || yy >= h as isize || xx >= w as isize {
                            continue;
                        }
                        let j = yy as usize * w + xx as usize;
                        if img[j] != 0 && label[j] == 0 {
                            label[j] = n;
                            stack.push(j);
                        }
                    }
                }
            }
        }
        (label, n)
    }

    fn neighbour_count(img: &[u8], w: usize, h: usize, i: usize) -> usize {
        let (y, x) = ((i / w) as isize, (i % w) as isize);
        let mut n = 0;
        for dy in -1..=1isize {
            for dx in -1..=1isize {
                let (yy, xx) = (y + dy, x + dx);
                if (dy, dx) != (0, 0)
                    && yy >= 0
                    && xx >= 0
                    && yy < h as isize
                    && xx < w as isize
                    && img[yy as usize * w + xx as usize] != 0
                {
                    n += 1;
                }
            }
        }
        n
    }

    /// One pixel wide: no 2 x 2 block is all foreground.
    fn has_full_2x2(img: &[u8], w: usize, h: usize) -> bool {
        (0..h - 1).any(|y| {
            (0..w - 1).any(|x| {
                let i = y * w + x;
                img[i] != 0 && img[i + 1] != 0 && img[i + w] != 0 && img[i + w + 1] != 0
            })
        })
    }

    fn is_subset(a: &[u8], b: &[u8]) -> bool {
        a.iter().zip(b).all(|(&x, &y)| x == 0 || y != 0)
    }

    fn pixels(img: &[u8], w: usize) -> Vec<(usize, usize)> {
        (0..img.len())
            .filter(|&i| img[i] != 0)
            .map(|i| (i % w, i / w))
            .collect()
    }

    /// Textbook Hilditch with N_c^8: every foreground pixel in every pass, no worklist.
    fn reference(img: &[u8], w: usize, h: usize) -> Vec<u8> {
        let at = |p: &[i8], x: isize, y: isize| -> i8 {
            if x < 0 || y < 0 || x >= w as isize || y >= h as isize {
                0
            } else {
                p[y as usize * w + x as usize]
            }
        };
        let nc8 = |x: &[i8; 9]| -> i32 {
            let b = |k: usize| 1 - x[k % 8].abs() as i32;
            (0..4)
                .map(|j| 2 * j)
                .map(|k| b(k) - b(k) * b(k + 1) * b(k + 2))
                .sum()
        };
        // 1 foreground, -1 marked, 0 background.
        let mut p: Vec<i8> = img.iter().map(|&v| (v != 0) as i8).collect();
        loop {
            let mut changed = false;
            for y in 0..h as isize {
                for x in 0..w as isize {
                    if p[y as usize * w + x as usize] != 1 {
                        continue;
                    }
                    let d = [
                        (1, 0),
                        (1, -1),
                        (0, -1),
                        (-1, -1),
                        (-1, 0),
                        (-1, 1),
                        (0, 1),
                        (1, 1),
                    ];
                    let mut n = [0i8; 9];
                    for k in 0..8 {
                        n[k] = at(&p, x + d[k].0, y + d[k].1);
                    }
                    n[8] = n[0];
                    let border = [0, 2, 4, 6].iter().any(|&k| n[k] == 0);
                    let count = n[..8].iter().filter(|&&v| v != 0).count();
                    let unmarked = n[..8].iter().filter(|&&v| v == 1).count();
                    if !border || count < 2 || unmarked == 0 || nc8(&n) != 1 {
                        continue;
                    }
                    let keeps = (0..8).all(|k| {
                        if n[k] != -1 {
                            return true;
                        }
                        let mut m = n;
                        m[k] = 0;
                        nc8(&m) == 1
                    });
                    if keeps {
                        p[y as usize * w + x as usize] = -1;
                        changed = true;
                    }
                }
            }
            if !changed {
                break;
            }
            for v in p.iter_mut() {
                if *v == -1 {
                    *v = 0;
                }
            }
        }
        p.iter().map(|&v| (v == 1) as u8).collect()
    }

    /// The invariants every result must have. (A 2 x 2 block may remain where four diagonal
    /// arms meet, so one-pixel width is checked by the tests of strokes.)
    fn check(img: &[u8], w: usize, h: usize) -> Vec<u8> {
        let t = hilditch(img, w, h).unwrap();
        assert!(is_subset(&t, img), "not a subset:\n{}", render(&t, w));
        assert_eq!(components(&t, w, h).1, components(img, w, h).1);
        assert_eq!(hilditch(&t, w, h).unwrap(), t, "not idempotent");
        assert_eq!(
            t,
            reference(img, w, h),
            "differs from the full-scan reference"
        );
        t
    }

    #[test]
    fn connectivity_numbers() {
        // Isolated pixel, a line end, a pixel inside a straight line, a diagonal line.
        assert_eq!(CONNECTIVITY8[0], 0);
        assert_eq!(CONNECTIVITY8[0b0000_0001], 1);
        assert_eq!(CONNECTIVITY8[0b0001_0001], 2);
        assert_eq!(CONNECTIVITY8[0b0010_0010], 2);
        // Corner of a filled block (E, SE, S): deletable.
        assert_eq!(CONNECTIVITY8[0b1100_0001], 1);
        // Interior pixel.
        assert_eq!(CONNECTIVITY8[0xff], 0);
        // Diagonal neighbours NE and N touch: one component.
        assert_eq!(CONNECTIVITY8[0b0000_0110], 1);
    }

    #[test]
    fn diagonal_lines_are_kept_exactly() {
        let (w, h) = (40, 40);
        for anti in [false, true] {
            let mut img = vec![0u8; w * h];
            for k in 2..38 {
                let x = if anti { w - 1 - k } else { k };
                img[k * w + x] = 1;
            }
            assert_eq!(check(&img, w, h), img);
        }
        // A zig-zag of diagonal segments too.
        let (img, w, h) = parse(&[
            "..........",
            ".#.....#..",
            "..#...#.#.",
            "...#.#...#",
            "....#.....",
        ]);
        assert_eq!(check(&img, w, h), img);
    }

    #[test]
    fn isolated_pixels_and_line_ends_are_kept() {
        let (img, w, h) = parse(&[
            "#.........",
            "..........",
            "...#......",
            "......####",
            "..........",
        ]);
        assert_eq!(check(&img, w, h), img);
        // A 2 x 2 block is no line but must not vanish.
        let (img, w, h) = parse(&["....", ".##.", ".##.", "...."]);
        let t = check(&img, w, h);
        assert!(t.iter().any(|&v| v != 0));
    }

    #[test]
    fn two_pixel_wide_horizontal_line_becomes_one_pixel_wide() {
        let (w, h) = (30, 8);
        let mut img = vec![0u8; w * h];
        for y in 3..5 {
            for x in 4..26 {
                img[y * w + x] = 1;
            }
        }
        let t = check(&img, w, h);
        assert!(!has_full_2x2(&t, w, h), "{}", render(&t, w));
        assert_eq!(components(&t, w, h).1, 1);
        let p = pixels(&t, w);
        let (xmin, xmax) = (p.iter().map(|q| q.0).min(), p.iter().map(|q| q.0).max());
        assert!(
            xmin.unwrap() <= 5 && xmax.unwrap() >= 24,
            "{}",
            render(&t, w)
        );
        for x in xmin.unwrap()..=xmax.unwrap() {
            assert_eq!(
                p.iter().filter(|q| q.0 == x).count(),
                1,
                "column {x}:\n{}",
                render(&t, w)
            );
        }
    }

    #[test]
    fn two_pixel_wide_diagonal_line_becomes_one_pixel_wide() {
        let (w, h) = (30, 30);
        let mut img = vec![0u8; w * h];
        for k in 3..26 {
            img[k * w + k] = 1;
            img[k * w + k + 1] = 1;
        }
        let t = check(&img, w, h);
        assert!(!has_full_2x2(&t, w, h), "{}", render(&t, w));
        assert_eq!(components(&t, w, h).1, 1);
        let p = pixels(&t, w);
        // Ends within a pixel of the input's ends (3,3)-(4,3) and (25,25)-(26,25).
        let first = p.iter().min_by_key(|q| q.0 + q.1).unwrap();
        let last = p.iter().max_by_key(|q| q.0 + q.1).unwrap();
        assert!(first.0 <= 5 && first.1 <= 4, "{}", render(&t, w));
        assert!(last.0 >= 25 && last.1 >= 24, "{}", render(&t, w));
        // One pixel wide: a path where every pixel has at most two neighbours, with two ends.
        let degrees: Vec<usize> = (0..t.len())
            .filter(|&i| t[i] != 0)
            .map(|i| neighbour_count(&t, w, h, i))
            .collect();
        assert!(degrees.iter().all(|&d| d <= 2), "{}", render(&t, w));
        assert_eq!(degrees.iter().filter(|&&d| d == 1).count(), 2);
    }

    #[test]
    fn branching_shape_keeps_its_branch_point() {
        // A "T" of 3-pixel-wide strokes.
        let (w, h) = (31, 25);
        let mut img = vec![0u8; w * h];
        for y in 3..6 {
            for x in 3..28 {
                img[y * w + x] = 1;
            }
        }
        for y in 6..22 {
            for x in 14..17 {
                img[y * w + x] = 1;
            }
        }
        let t = check(&img, w, h);
        assert!(!has_full_2x2(&t, w, h), "{}", render(&t, w));
        assert_eq!(components(&t, w, h).1, 1);
        let branch: Vec<usize> = (0..t.len())
            .filter(|&i| t[i] != 0 && neighbour_count(&t, w, h, i) >= 3)
            .collect();
        assert!(!branch.is_empty(), "no branch point:\n{}", render(&t, w));
        // The branch point sits where the strokes meet.
        assert!(
            branch
                .iter()
                .any(|&i| (13..=17).contains(&(i % w)) && (3..=6).contains(&(i / w))),
            "{}",
            render(&t, w)
        );
        // Three arms reaching near the stroke ends.
        let p = pixels(&t, w);
        assert!(p.iter().any(|q| q.0 <= 5) && p.iter().any(|q| q.0 >= 25));
        assert!(p.iter().any(|q| q.1 >= 19));
    }

    #[test]
    fn filled_rectangle_becomes_a_skeleton_inside_it() {
        let (w, h) = (40, 20);
        let mut img = vec![0u8; w * h];
        for y in 4..15 {
            for x in 5..35 {
                img[y * w + x] = 1;
            }
        }
        let t = check(&img, w, h);
        assert!(!has_full_2x2(&t, w, h), "{}", render(&t, w));
        let p = pixels(&t, w);
        assert!(p.len() < 80, "{}", render(&t, w));
        // Mostly the middle row, nothing on the rectangle's rim except corner spurs' ends.
        let middle = p.iter().filter(|q| (8..=10).contains(&q.1)).count();
        assert!(middle * 2 > p.len(), "{}", render(&t, w));
        assert!(p.iter().filter(|q| q.1 == 4 || q.1 == 14).count() <= 4);
    }

    #[test]
    fn random_blobs_match_the_full_scan_reference() {
        // Deterministic pseudo-random blobs (xorshift), smoothed so that strokes are thick.
        let (w, h): (usize, usize) = (64, 48);
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        for density in [3u64, 5, 7] {
            let noise: Vec<u8> = (0..w * h)
                .map(|_| {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    (s % 10 < density) as u8
                })
                .collect();
            let img: Vec<u8> = (0..w * h)
                .map(|i| {
                    let (y, x) = (i / w, i % w);
                    let mut n = 0;
                    for yy in y.saturating_sub(1)..(y + 2).min(h) {
                        for xx in x.saturating_sub(1)..(x + 2).min(w) {
                            n += noise[yy * w + xx] as usize;
                        }
                    }
                    (n >= 5) as u8
                })
                .collect();
            check(&img, w, h);
        }
    }

    #[test]
    fn bool_and_u8_images_agree_and_any_nonzero_is_foreground() {
        let (img, w, h) = parse(&["......", ".####.", ".####.", ".####.", "......"]);
        let b: Vec<bool> = img.iter().map(|&v| v != 0).collect();
        let u: Vec<u8> = img.iter().map(|&v| v * 200).collect();
        assert_eq!(hilditch(&b, w, h).unwrap(), hilditch(&u, w, h).unwrap());
    }

    #[test]
    fn wrong_length_and_empty_images() {
        let err = hilditch(&[0u8; 11], 4, 3).unwrap_err();
        assert!(err.to_string().contains("`image`"), "{err}");
        assert!(hilditch(&[0u8; 4], usize::MAX, 2).is_err());
        assert!(hilditch::<u8>(&[], 0, 5).unwrap().is_empty());
    }

    #[test]
    fn blocks_unshuffle_like_depth_to_space_and_crop() {
        // Values that name their plane and cell, so that every pixel is checked for its source.
        let (block, rows, cols) = (4, 3, 5);
        let value = |k: usize, r: usize, c: usize| (k * 100 + r * 10 + c) as f32;
        let mut blocks = vec![0.0; block * block * rows * cols];
        for k in 0..block * block {
            for r in 0..rows {
                for c in 0..cols {
                    blocks[(k * rows + r) * cols + c] = value(k, r, c);
                }
            }
        }
        let (height, width) = (10, 19); // cropped: the cells cover 12 x 20
        for threshold in [-1.0, 555.0, 1e9, f32::NAN] {
            let map = blocks_above(&blocks, block, rows, cols, threshold, height, width).unwrap();
            assert_eq!(map.len(), height * width);
            for y in 0..height {
                for x in 0..width {
                    let v = value((y % block) * block + x % block, y / block, x / block);
                    assert_eq!(
                        map[y * width + x],
                        (v > threshold) as u8,
                        "({y}, {x}) at {threshold}"
                    );
                }
            }
        }
        // A NaN output is never an edge.
        blocks[0] = f32::NAN;
        assert_eq!(
            blocks_above(&blocks, block, rows, cols, -1.0, 1, 1).unwrap(),
            vec![0]
        );
    }

    #[test]
    fn blocks_of_the_wrong_size_are_refused() {
        let err = blocks_above(&[0.0; 15], 2, 2, 2, 0.0, 4, 4).unwrap_err();
        assert!(err.to_string().contains("`blocks`"), "{err}");
        let err = blocks_above(&[0.0; 16], 2, 2, 2, 0.0, 5, 4).unwrap_err();
        assert!(err.to_string().contains("does not fit"), "{err}");
        assert!(blocks_above(&[], 0, 0, 0, 0.0, 0, 0).is_err());
        assert!(blocks_above(&[], 1 << 40, 0, 0, 0.0, 0, 0).is_err());
        assert!(blocks_above(&[0.0; 16], 2, 2, 2, 0.0, 0, 0)
            .unwrap()
            .is_empty());
    }
}
