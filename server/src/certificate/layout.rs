//! A small page-flow layout over krilla: text lines, table rows and vector paths are
//! collected per page first (so every page can say "page n of m"), then drawn.
//!
//! Coordinates are PDF points on A4 with the origin at the top left (krilla's), y down.

use std::sync::Arc;

use krilla::color::rgb;
use krilla::geom::{PathBuilder, Point};
use krilla::num::NormalizedF32;
use krilla::page::PageSettings;
use krilla::paint::{Fill, Stroke};
use krilla::text::{Font, TextDirection};

pub const PAGE_W: f32 = 595.28;
pub const PAGE_H: f32 = 841.89;
pub const MARGIN_X: f32 = 50.0;
pub const TOP: f32 = 72.0;
pub const BOTTOM: f32 = PAGE_H - 60.0;
pub const CONTENT_W: f32 = PAGE_W - 2.0 * MARGIN_X;

/// DejaVu Sans (Bitstream Vera licence, see `assets/fonts/LICENSE-DejaVu.txt`),
/// embedded so the certificate reads the same on every viewer and printer, with the
/// Greek, Cyrillic and math signs the station writes (ρ, ±, γ, β, П, names).
const REGULAR: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
const BOLD: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans-Bold.ttf");

/// Fonts that cover the scripts DejaVu Sans lacks (CJK, Hangul, Thai), looked for under
/// the font directory (`--font-dir`, default `/usr/share/fonts`) by their Debian file
/// names (`fonts-noto-cjk`, `fonts-thai-tlwg`), regular and bold; `(file, face index)`.
const FALLBACKS: &[(&str, &str, u32)] = &[
    ("NotoSansCJK-Regular.ttc", "NotoSansCJK-Bold.ttc", 0),
    ("Garuda.ttf", "Garuda-Bold.ttf", 0),
    ("Garuda.otf", "Garuda-Bold.otf", 0),
    ("NotoSansThai-Regular.ttf", "NotoSansThai-Bold.ttf", 0),
];

/// One font at hand: krilla's handle for drawing, the bytes for coverage and widths.
#[derive(Clone)]
struct FaceData {
    font: Font,
    data: Arc<Vec<u8>>,
    index: u32,
}

impl FaceData {
    fn load(data: Arc<Vec<u8>>, index: u32) -> Option<FaceData> {
        let font = Font::new(krilla::Data::from(data.clone()), index)?;
        rustybuzz::Face::from_slice(&data, index)?;
        Some(FaceData { font, data, index })
    }

    fn covers(&self, c: char) -> bool {
        rustybuzz::ttf_parser::Face::parse(&self.data, self.index)
            .ok()
            .and_then(|f| f.glyph_index(c))
            .is_some()
    }

    /// The shaped advance of `text` at `size`, points.
    fn width(&self, text: &str, size: f32) -> f32 {
        let Some(face) = rustybuzz::Face::from_slice(&self.data, self.index) else {
            return text_width(text, size);
        };
        let mut buffer = rustybuzz::UnicodeBuffer::new();
        buffer.push_str(text);
        buffer.guess_segment_properties();
        let out = rustybuzz::shape(&face, &[], buffer);
        let adv: i32 = out.glyph_positions().iter().map(|p| p.x_advance).sum();
        adv as f32 * size / face.units_per_em() as f32
    }
}

/// The certificate's fonts: DejaVu Sans first, then each fallback found, per weight.
pub struct Fonts {
    regular: Vec<FaceData>,
    bold: Vec<FaceData>,
    /// The fallback files found (for the log).
    pub found: Vec<String>,
}

fn find_file(dir: &std::path::Path, name: &str, depth: usize) -> Option<std::path::PathBuf> {
    let entries = std::fs::read_dir(dir).ok()?;
    let mut subdirs = Vec::new();
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            subdirs.push(p);
        } else if p.file_name().is_some_and(|n| n == name) {
            return Some(p);
        }
    }
    if depth == 0 {
        return None;
    }
    subdirs.sort();
    subdirs.iter().find_map(|d| find_file(d, name, depth - 1))
}

impl Fonts {
    /// DejaVu Sans (embedded in the binary) and the fallbacks under `font_dir`.
    pub fn load(font_dir: &std::path::Path) -> anyhow::Result<Fonts> {
        let own = |b: &'static [u8]| Arc::new(b.to_vec());
        let regular = FaceData::load(own(REGULAR), 0)
            .ok_or_else(|| anyhow::anyhow!("the embedded regular font does not parse"))?;
        let bold = FaceData::load(own(BOLD), 0)
            .ok_or_else(|| anyhow::anyhow!("the embedded bold font does not parse"))?;
        let mut fonts = Fonts {
            regular: vec![regular],
            bold: vec![bold],
            found: Vec::new(),
        };
        for (reg, bld, index) in FALLBACKS {
            let Some(path) = find_file(font_dir, reg, 4) else {
                continue;
            };
            let Some(r) = std::fs::read(&path)
                .ok()
                .and_then(|d| FaceData::load(Arc::new(d), *index))
            else {
                tracing::warn!(font = %path.display(), "a fallback font does not parse; skipped");
                continue;
            };
            let b = find_file(font_dir, bld, 4)
                .and_then(|p| std::fs::read(p).ok())
                .and_then(|d| FaceData::load(Arc::new(d), *index))
                .unwrap_or_else(|| r.clone());
            fonts.found.push(path.display().to_string());
            fonts.regular.push(r);
            fonts.bold.push(b);
        }
        Ok(fonts)
    }

    fn list(&self, bold: bool) -> &[FaceData] {
        if bold { &self.bold } else { &self.regular }
    }

    /// The characters of `pages`' text no font covers (sorted, once each).
    pub fn uncovered(&self, pages: &[Vec<Op>]) -> Vec<char> {
        let mut missing = std::collections::BTreeSet::new();
        let mut seen = std::collections::HashSet::new();
        for op in pages.iter().flatten() {
            if let Op::Text { text, .. } = op {
                for c in text.chars() {
                    if c.is_whitespace() || c.is_control() || !seen.insert(c) {
                        continue;
                    }
                    if !self.regular.iter().any(|f| f.covers(c)) {
                        missing.insert(c);
                    }
                }
            }
        }
        missing.into_iter().collect()
    }

    /// `text` cut into runs, each with the first font that covers its characters
    /// (spaces and combining marks stay with the run they are in; a character no
    /// font covers goes with the first font, which draws it as a box).
    fn runs<'t>(&self, text: &'t str, bold: bool) -> Vec<(&'t str, &FaceData)> {
        let fonts = self.list(bold);
        let mut out: Vec<(&str, &FaceData)> = Vec::new();
        let mut start = 0;
        let mut current: Option<usize> = None;
        for (i, c) in text.char_indices() {
            let sticky = c.is_whitespace() || is_mark(c);
            let pick = if sticky && current.is_some() {
                current
            } else {
                Some(fonts.iter().position(|f| f.covers(c)).unwrap_or(0))
            };
            if pick != current {
                if let Some(k) = current
                    && i > start
                {
                    out.push((&text[start..i], &fonts[k]));
                }
                start = i;
                current = pick;
            }
        }
        if let Some(k) = current
            && start < text.len()
        {
            out.push((&text[start..], &fonts[k]));
        }
        out
    }
}

/// Combining marks that must stay with their base character's font (Thai vowels and
/// tone marks, the general combining diacritics).
fn is_mark(c: char) -> bool {
    matches!(c as u32,
        0x0300..=0x036F | 0x0E31 | 0x0E34..=0x0E3A | 0x0E47..=0x0E4E | 0x1AB0..=0x1AFF
        | 0x20D0..=0x20FF | 0xFE20..=0xFE2F | 0x3099..=0x309A)
}

/// Rough advance of a DejaVu Sans character, in em (digits are 0.636 em): used only to
/// wrap long text and to right-align short labels, never to place table cells.
const EM_PER_CHAR: f32 = 0.6;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Color(pub u8, pub u8, pub u8);

pub const BLACK: Color = Color(0, 0, 0);
pub const GREY: Color = Color(110, 110, 110);
pub const LIGHT: Color = Color(200, 200, 200);

/// One drawing operation on a page.
#[derive(Debug, Clone)]
pub enum Op {
    Text {
        x: f32,
        y: f32,
        size: f32,
        bold: bool,
        color: Color,
        text: String,
    },
    /// A polyline (closed: a polygon), stroked.
    Path {
        points: Vec<(f32, f32)>,
        width: f32,
        color: Color,
        closed: bool,
        dash: bool,
    },
    /// A filled rectangle.
    Rect {
        x: f32,
        y: f32,
        w: f32,
        h: f32,
        color: Color,
    },
}

/// Pages being laid out, with a cursor on the current one.
pub struct Doc {
    pub pages: Vec<Vec<Op>>,
    /// Baseline position of the next line.
    pub y: f32,
}

impl Default for Doc {
    fn default() -> Self {
        Doc::new()
    }
}

pub fn text_width(text: &str, size: f32) -> f32 {
    text.chars().count() as f32 * size * EM_PER_CHAR
}

impl Doc {
    pub fn new() -> Doc {
        Doc {
            pages: vec![Vec::new()],
            y: TOP,
        }
    }

    pub fn new_page(&mut self) {
        self.pages.push(Vec::new());
        self.y = TOP;
    }

    /// Starts a new page unless `h` more points fit on this one.
    pub fn need(&mut self, h: f32) {
        if self.y + h > BOTTOM {
            self.new_page();
        }
    }

    pub fn push(&mut self, op: Op) {
        self.pages.last_mut().expect("a page").push(op);
    }

    pub fn text_at(&mut self, x: f32, y: f32, size: f32, bold: bool, color: Color, text: &str) {
        self.push(Op::Text {
            x,
            y,
            size,
            bold,
            color,
            text: text.to_string(),
        });
    }

    /// A paragraph wrapped to the content width.
    pub fn paragraph(&mut self, text: &str, size: f32, bold: bool) {
        let max_chars = ((CONTENT_W / (size * EM_PER_CHAR)) as usize).max(20);
        for line in wrap(text, max_chars) {
            self.need(size * 1.4);
            self.text_at(MARGIN_X, self.y, size, bold, BLACK, &line);
            self.y += size * 1.4;
        }
    }

    pub fn heading(&mut self, text: &str) {
        self.need(60.0);
        self.y += 8.0;
        self.text_at(MARGIN_X, self.y, 12.0, true, BLACK, text);
        self.y += 4.0;
        self.push(Op::Path {
            points: vec![(MARGIN_X, self.y), (MARGIN_X + CONTENT_W, self.y)],
            width: 0.5,
            color: GREY,
            closed: false,
            dash: false,
        });
        self.y += 14.0;
    }

    /// A "label: value" line with the value at a fixed column.
    pub fn field(&mut self, label: &str, value: &str) {
        let size = 9.5;
        let col = MARGIN_X + 150.0;
        let max_chars = (((CONTENT_W - 150.0) / (size * EM_PER_CHAR)) as usize).max(20);
        let lines = wrap(value, max_chars);
        self.need(size * 1.45 * lines.len() as f32);
        self.text_at(MARGIN_X, self.y, size, true, BLACK, label);
        for line in lines {
            self.text_at(col, self.y, size, false, BLACK, &line);
            self.y += size * 1.45;
        }
    }

    /// One table row: cells at the given x offsets (from the left margin).
    pub fn row(&mut self, cols: &[f32], cells: &[String], bold: bool) {
        let size = 8.5;
        self.need(size * 1.5);
        for (x, c) in cols.iter().zip(cells) {
            self.text_at(MARGIN_X + x, self.y, size, bold, BLACK, c);
        }
        self.y += size * 1.5;
    }

    pub fn rule(&mut self) {
        self.push(Op::Path {
            points: vec![
                (MARGIN_X, self.y - 8.0),
                (MARGIN_X + CONTENT_W, self.y - 8.0),
            ],
            width: 0.3,
            color: LIGHT,
            closed: false,
            dash: false,
        });
    }

    pub fn gap(&mut self, h: f32) {
        self.y += h;
    }
}

/// Greedy word wrap at `max_chars` characters (long words are cut).
pub fn wrap(text: &str, max_chars: usize) -> Vec<String> {
    let mut lines = Vec::new();
    let mut cur = String::new();
    for word in text.split_whitespace() {
        let wl = word.chars().count();
        let cl = cur.chars().count();
        if cl > 0 && cl + 1 + wl > max_chars {
            lines.push(std::mem::take(&mut cur));
        }
        if !cur.is_empty() {
            cur.push(' ');
        }
        cur.push_str(word);
        while cur.chars().count() > max_chars {
            let head: String = cur.chars().take(max_chars).collect();
            let tail: String = cur.chars().skip(max_chars).collect();
            lines.push(head);
            cur = tail;
        }
    }
    if !cur.is_empty() || lines.is_empty() {
        lines.push(cur);
    }
    lines
}

fn paint(c: Color) -> krilla::paint::Paint {
    rgb::Color::new(c.0, c.1, c.2).into()
}

/// Draws the pages with `fonts` (per-glyph fallback); `decorate(page, pages)` adds the
/// header/footer ops of each page.
pub fn render(
    pages: &[Vec<Op>],
    decorate: impl Fn(usize, usize) -> Vec<Op>,
    metadata: krilla::metadata::Metadata,
    fonts: &Fonts,
) -> anyhow::Result<Vec<u8>> {
    let mut document = krilla::Document::new();
    document.set_metadata(metadata);
    let total = pages.len();
    for (i, ops) in pages.iter().enumerate() {
        let settings =
            PageSettings::from_wh(PAGE_W, PAGE_H).ok_or_else(|| anyhow::anyhow!("page size"))?;
        let mut page = document.start_page_with(settings);
        let mut surface = page.surface();
        let extra = decorate(i + 1, total);
        for op in ops.iter().chain(extra.iter()) {
            match op {
                Op::Text {
                    x,
                    y,
                    size,
                    bold: b,
                    color,
                    text,
                } => {
                    surface.set_stroke(None);
                    surface.set_fill(Some(Fill {
                        paint: paint(*color),
                        opacity: NormalizedF32::ONE,
                        rule: Default::default(),
                    }));
                    let mut at = *x;
                    for (run, face) in fonts.runs(text, *b) {
                        surface.draw_text(
                            Point::from_xy(at, *y),
                            face.font.clone(),
                            *size,
                            run,
                            false,
                            TextDirection::Auto,
                        );
                        at += face.width(run, *size);
                    }
                }
                Op::Path {
                    points,
                    width,
                    color,
                    closed,
                    dash,
                } => {
                    if points.len() < 2 {
                        continue;
                    }
                    let mut pb = PathBuilder::new();
                    pb.move_to(points[0].0, points[0].1);
                    for p in &points[1..] {
                        pb.line_to(p.0, p.1);
                    }
                    if *closed {
                        pb.close();
                    }
                    let Some(path) = pb.finish() else { continue };
                    surface.set_fill(None);
                    surface.set_stroke(Some(Stroke {
                        paint: paint(*color),
                        width: *width,
                        dash: dash.then(|| krilla::paint::StrokeDash {
                            array: vec![2.0, 2.0],
                            offset: 0.0,
                        }),
                        ..Default::default()
                    }));
                    surface.draw_path(&path);
                }
                Op::Rect { x, y, w, h, color } => {
                    let mut pb = PathBuilder::new();
                    pb.move_to(*x, *y);
                    pb.line_to(x + w, *y);
                    pb.line_to(x + w, y + h);
                    pb.line_to(*x, y + h);
                    pb.close();
                    let Some(path) = pb.finish() else { continue };
                    surface.set_stroke(None);
                    surface.set_fill(Some(Fill {
                        paint: paint(*color),
                        opacity: NormalizedF32::ONE,
                        rule: Default::default(),
                    }));
                    surface.draw_path(&path);
                }
            }
        }
        surface.finish();
        page.finish();
    }
    document
        .finish()
        .map_err(|e| anyhow::anyhow!("writing the PDF: {e:?}"))
}

#[cfg(test)]
mod tests {
    use super::wrap;

    #[test]
    fn wrap_keeps_words_and_cuts_long_ones() {
        assert_eq!(wrap("a bb ccc", 4), vec!["a bb", "ccc"]);
        assert_eq!(wrap("abcdefgh", 3), vec!["abc", "def", "gh"]);
        assert_eq!(wrap("", 10), vec![""]);
    }
}
