//! Minimal self-contained HTML report pages: headings, markdown-like tables and embedded images
//! (relative links).

use std::fmt::Write as _;

/// An HTML page assembled section by section.
#[derive(Default)]
pub struct Page {
    title: String,
    body: String,
}

/// Escape text for HTML.
pub fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

impl Page {
    pub fn new(title: &str) -> Self {
        Self { title: title.to_string(), body: String::new() }
    }
    pub fn heading(&mut self, level: u8, text: &str) -> &mut Self {
        let l = level.clamp(1, 6);
        let _ = writeln!(self.body, "<h{l}>{}</h{l}>", escape(text));
        self
    }
    pub fn paragraph(&mut self, text: &str) -> &mut Self {
        let _ = writeln!(self.body, "<p>{}</p>", escape(text));
        self
    }
    /// A table with a header row.
    pub fn table(&mut self, header: &[String], rows: &[Vec<String>]) -> &mut Self {
        self.body.push_str("<table>\n<tr>");
        for h in header {
            let _ = write!(self.body, "<th>{}</th>", escape(h));
        }
        self.body.push_str("</tr>\n");
        for r in rows {
            self.body.push_str("<tr>");
            for c in r {
                let _ = write!(self.body, "<td>{}</td>", escape(c));
            }
            self.body.push_str("</tr>\n");
        }
        self.body.push_str("</table>\n");
        self
    }
    /// A grid of images (paths relative to the page) with captions.
    pub fn image_grid(&mut self, images: &[(String, String)], width_px: usize) -> &mut Self {
        self.body.push_str("<div class=\"grid\">\n");
        for (src, cap) in images {
            let _ = writeln!(
                self.body,
                "<figure><img src=\"{}\" width=\"{width_px}\"><figcaption>{}</figcaption></figure>",
                escape(src),
                escape(cap)
            );
        }
        self.body.push_str("</div>\n");
        self
    }
    pub fn render(&self) -> String {
        format!(
            "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>{t}</title>\n<style>\
body{{font-family:sans-serif;margin:2em;max-width:1400px}}table{{border-collapse:collapse;margin:1em 0}}\
td,th{{border:1px solid #bbb;padding:4px 8px;text-align:right}}th{{background:#eee}}\
.grid{{display:flex;flex-wrap:wrap;gap:8px}}figure{{margin:0}}figcaption{{font-size:12px;text-align:center}}\
</style></head><body>\n{b}</body></html>\n",
            t = escape(&self.title),
            b = self.body
        )
    }
}
