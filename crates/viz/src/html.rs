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
    /// The simple markdown the reports write: `#` headings, `|` tables (the second line the
    /// separator), other lines as paragraphs; `**`, `*` and backticks are dropped.
    pub fn markdown(&mut self, md: &str) -> &mut Self {
        let plain = |s: &str| s.replace("**", "").replace(['*', '`'], "");
        let cells = |line: &str| -> Vec<String> {
            line.trim().trim_matches('|').split('|').map(|c| plain(c.trim())).collect()
        };
        let mut lines = md.lines().peekable();
        while let Some(line) = lines.next() {
            let t = line.trim();
            if t.is_empty() {
                continue;
            }
            if let Some(h) = t.strip_prefix('#') {
                let level = 1 + h.chars().take_while(|&c| c == '#').count();
                self.heading(level as u8, h.trim_start_matches('#').trim());
            } else if t.starts_with('|') {
                let header = cells(t);
                let mut rows = Vec::new();
                while let Some(next) = lines.peek().filter(|l| l.trim().starts_with('|')) {
                    if !next.contains("---") {
                        rows.push(cells(next));
                    }
                    lines.next();
                }
                self.table(&header, &rows);
            } else {
                self.paragraph(&plain(t));
            }
        }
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

#[cfg(test)]
mod tests {
    use super::Page;

    #[test]
    fn markdown_tables_and_headings_become_html() {
        let mut page = Page::new("t");
        page.markdown("# Table 3.1: x\n\nSome *note* with `code`.\n\n| A | B |\n|---|---|\n| 1 | <2> |\n| 3 | 4 |\n");
        let html = page.render();
        assert!(html.contains("<h1>Table 3.1: x</h1>"), "{html}");
        assert!(html.contains("<p>Some note with code.</p>"), "{html}");
        assert!(html.contains("<th>A</th><th>B</th>"), "{html}");
        assert!(html.contains("<td>1</td><td>&lt;2&gt;</td>"), "{html}");
        assert_eq!(html.matches("<tr>").count(), 3);
    }
}
