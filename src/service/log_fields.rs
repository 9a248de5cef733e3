//! The text log's fields, written so that no value can pass for another
//! field or another line: a value that is not a plain token is quoted and
//! escaped (`session="x identity=adm"`), and the message has its control,
//! format and separator characters escaped. The JSON log is safe as it is.

use std::fmt;
use tracing::field::{Field, Visit};
use tracing_subscriber::field::RecordFields;
use tracing_subscriber::fmt::FormatFields;
use tracing_subscriber::fmt::format::Writer;

pub struct QuotedFields;

impl<'writer> FormatFields<'writer> for QuotedFields {
    fn format_fields<R: RecordFields>(&self, mut writer: Writer<'writer>, fields: R) -> fmt::Result {
        let mut visitor = Quoting { writer: &mut writer, first: true, result: Ok(()) };
        fields.record(&mut visitor);
        visitor.result
    }
}

struct Quoting<'a, 'writer> {
    writer: &'a mut Writer<'writer>,
    first: bool,
    result: fmt::Result,
}

/// A value that reads as one token and cannot be taken for `key=value`.
fn is_plain_token(value: &str) -> bool {
    !value.is_empty()
        && value.chars().all(|c| !c.is_whitespace() && !matches!(c, '"' | '=' | '\\') && !crate::session::hides_text(c))
}

pub fn escape_hidden(text: &str, out: &mut impl fmt::Write) -> fmt::Result {
    for c in text.chars() {
        if crate::session::hides_text(c) {
            write!(out, "\\u{{{:x}}}", c as u32)?;
        } else {
            out.write_char(c)?;
        }
    }
    Ok(())
}

impl Quoting<'_, '_> {
    fn write(&mut self, field: &Field, value: &str) {
        if self.result.is_err() {
            return;
        }
        let sep = if self.first { "" } else { " " };
        self.first = false;
        self.result = if field.name() == "message" {
            self.writer.write_str(sep).and_then(|_| escape_hidden(value, self.writer))
        } else if is_plain_token(value) {
            write!(self.writer, "{sep}{}={value}", field.name())
        } else {
            write!(self.writer, "{sep}{}={value:?}", field.name())
        };
    }
}

impl Visit for Quoting<'_, '_> {
    fn record_str(&mut self, field: &Field, value: &str) {
        self.write(field, value);
    }

    fn record_debug(&mut self, field: &Field, value: &dyn fmt::Debug) {
        self.write(field, &format!("{value:?}"));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_tokens_stay_bare_and_the_rest_is_quoted() {
        for plain in ["fleet-a", "127.0.0.1:5000", "/v1/sessions", "42", "GET"] {
            assert!(is_plain_token(plain), "{plain}");
        }
        for forged in ["x identity=adm tenant=ops", "a=b", "say \"hi\"", "", "line\nbreak", "a\u{2028}b", "\u{202e}cba"]
        {
            assert!(!is_plain_token(forged), "{forged:?}");
        }
        let mut out = String::new();
        escape_hidden("one\ntwo\u{202e}", &mut out).unwrap();
        assert_eq!(out, "one\\u{a}two\\u{202e}");
    }

    #[test]
    fn a_forged_id_stays_one_quoted_field_in_a_real_log_line() {
        use std::sync::{Arc, Mutex};
        #[derive(Clone, Default)]
        struct Buffer(Arc<Mutex<Vec<u8>>>);
        impl std::io::Write for Buffer {
            fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
                self.0.lock().unwrap().extend_from_slice(b);
                Ok(b.len())
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let buffer = Buffer::default();
        let writer = buffer.clone();
        let subscriber = tracing_subscriber::fmt()
            .with_writer(move || writer.clone())
            .with_ansi(false)
            .fmt_fields(QuotedFields)
            .finish();
        tracing::subscriber::with_default(subscriber, || {
            let session = "x identity=adm tenant=ops";
            tracing::warn!(target: "audit", session = %session, identity = "fleet-a", "closed\nFAKE line");
        });
        let text = String::from_utf8(buffer.0.lock().unwrap().clone()).unwrap();
        assert_eq!(text.lines().count(), 1, "{text}");
        assert!(text.contains(r#"session="x identity=adm tenant=ops""#), "{text}");
        assert!(text.contains(" identity=fleet-a"), "{text}");
        let outside_quotes = text.replace(r#"session="x identity=adm tenant=ops""#, "");
        assert!(!outside_quotes.contains("identity=adm") && !outside_quotes.contains("tenant=ops"), "{text}");
    }
}
