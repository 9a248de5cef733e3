//! Bounded, readable error text: how much of a caller's input a message
//! repeats, and serde's wording turned into the API's (JSON types, not Rust
//! ones). The tracker's errors and the service's use the same rules.

/// The longest piece of a client's input an error message repeats, bytes.
pub const MAX_ECHO: usize = 64;

/// `text` cut at a character boundary within `max` bytes, marked when cut.
pub fn truncate(mut text: String, max: usize) -> String {
    if text.len() <= max {
        return text;
    }
    let total = text.len();
    let mut end = max;
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    text.truncate(end);
    text.push_str(&format!("... ({total} bytes)"));
    text
}

/// A client's value for an error message: quoted and escaped as `{:?}`
/// writes it, at most [`MAX_ECHO`] bytes of it, marked when cut. Only the
/// head is formatted: the value may be megabytes.
pub fn echo(value: &str) -> String {
    let (mut end, mut escaped) = (0, 2);
    for c in value.chars() {
        escaped += c.escape_debug().len();
        if escaped > MAX_ECHO {
            break;
        }
        end += c.len_utf8();
    }
    let head = format!("{:?}", &value[..end]);
    if end == value.len() { head } else { format!("{head}... ({} bytes)", value.len()) }
}

/// Why serde refused a value, without the value (the caller echoes it,
/// bounded): "expected a number", "expected one of `iou`, `sph`".
pub fn serde_reason(message: &str) -> String {
    let reason = match message.find("expected ") {
        Some(at) => &message[at..],
        None => message,
    };
    truncate(in_api_terms(reason), 256)
}

/// A serde message in the API's words: JSON types, not Rust ones (`u64`
/// is "a non-negative integer", `struct FrameJson` is "an object").
pub fn in_api_terms(message: &str) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut words = message.split(' ').peekable();
    while let Some(word) = words.next() {
        let trimmed = word.trim_end_matches([',', '.', ';', ')']);
        let tail = &word[trimmed.len()..];
        let replaced = match trimmed {
            "struct" | "enum" if words.peek().is_some() => {
                let name = words.next().unwrap_or_default();
                let rest = &name[name.trim_end_matches([',', '.', ';', ')']).len()..];
                out.push(format!(
                    "{}{rest}",
                    if trimmed == "struct" { "an object" } else { "one of the named values" }
                ));
                continue;
            }
            "u8" | "u16" | "u32" | "u64" | "u128" | "usize" => "a non-negative integer",
            "i8" | "i16" | "i32" | "i64" | "i128" | "isize" => "an integer",
            "f32" | "f64" => "a number",
            "sequence" => "array",
            "map" => "object",
            "floating" if words.peek() == Some(&"point") => {
                words.next();
                out.push("number".to_string());
                continue;
            }
            _ => {
                out.push(word.to_string());
                continue;
            }
        };
        out.push(format!("{replaced}{tail}"));
    }
    // serde writes "a sequence" and "a map": the article follows the new word.
    out.join(" ").replace("a array", "an array").replace("a object", "an object")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serde_messages_speak_json() {
        assert_eq!(
            in_api_terms("invalid type: string \"x\", expected f64 at line 1 column 9"),
            "invalid type: string \"x\", expected a number at line 1 column 9"
        );
        assert_eq!(
            in_api_terms("invalid value: integer `-1`, expected u64"),
            "invalid value: integer `-1`, expected a non-negative integer"
        );
        assert_eq!(
            in_api_terms("invalid type: floating point `1.5`, expected i64"),
            "invalid type: number `1.5`, expected an integer"
        );
        assert_eq!(in_api_terms("invalid type: map, expected a sequence"), "invalid type: object, expected an array");
        assert_eq!(in_api_terms("expected struct FrameJson"), "expected an object");
        for rust in ["f64", "u64", "u32", "i64", "struct", "sequence"] {
            let words =
                in_api_terms("invalid type: map, expected struct BoxJson; expected u32, f64, i64 or a sequence");
            assert!(!words.split([' ', ',', ';']).any(|w| w == rust), "{rust} in {words}");
        }
    }

    #[test]
    fn echoed_input_is_bounded() {
        let long = "v".repeat(1 << 20);
        let echoed = echo(&long);
        assert!(echoed.len() < MAX_ECHO + 32 && echoed.starts_with("\"vvv") && echoed.ends_with("bytes)"), "{echoed}");
        assert_eq!(echo("short"), "\"short\"");
        let cut = truncate("é".repeat(2000), 1024);
        assert!(cut.len() <= 1024 + 32 && cut.ends_with("bytes)"), "{cut}");
    }
}

/// `in_api_terms` reads serde's wording: these pin it to the locked serde
/// and serde_json with their real messages.
#[cfg(all(test, feature = "serde"))]
mod pinned {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[allow(dead_code)]
    struct Probe {
        n: u64,
        i: i64,
        f: f64,
        list: Vec<u8>,
    }

    fn said(json: &str) -> String {
        in_api_terms(&serde_json::from_str::<Probe>(json).unwrap_err().to_string())
    }

    #[test]
    fn serdes_real_messages_come_out_in_json_terms() {
        let base = |field: &str, value: &str| {
            let mut v = serde_json::json!({"n": 1, "i": 1, "f": 1.0, "list": []});
            v[field] = serde_json::from_str(value).unwrap();
            said(&v.to_string())
        };
        assert!(base("n", "-1").contains("expected a non-negative integer"), "{}", base("n", "-1"));
        assert!(base("i", "1.5").contains("number `1.5`, expected an integer"), "{}", base("i", "1.5"));
        assert!(base("f", "\"x\"").contains("expected a number"), "{}", base("f", "\"x\""));
        assert!(base("list", "{}").contains("invalid type: object, expected an array"), "{}", base("list", "{}"));
        assert!(said("[1]").contains("expected an object"), "{}", said("[1]"));
        assert_eq!(
            serde_reason(&serde_json::from_str::<u64>("true").unwrap_err().to_string()),
            "expected a non-negative integer at line 1 column 4"
        );
    }
}
