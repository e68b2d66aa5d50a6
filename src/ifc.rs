//! Reading what an IFC file says about itself: the STEP (ISO 10303-21) header.
//!
//! ```text
//! ISO-10303-21;
//! HEADER;
//! FILE_DESCRIPTION(...);
//! FILE_NAME(name, time_stamp, (author), (organization), preprocessor_version,
//!           originating_system, authorization);
//! FILE_SCHEMA(('IFC4'));
//! ENDSEC;
//! ```

/// How much of the file's start the header must fit in.
pub const MAX_HEADER_BYTES: usize = 256 * 1024;

/// What the STEP header says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StepHeader {
    /// The first FILE_SCHEMA entry, e.g. `IFC4`, `IFC2X3`, `IFC4X3_ADD2`.
    pub schema: String,
    /// FILE_NAME's 6th argument, the application that wrote the file (None when `$` or empty).
    pub originating_system: Option<String>,
    /// FILE_NAME's 5th argument.
    pub preprocessor_version: Option<String>,
}

/// Why a file is not IFC.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NotIfc {
    #[error(
        "not a STEP file: it does not start with `ISO-10303-21;` (ifcXML and ifcZIP are not supported)"
    )]
    NotStep,
    #[error("the STEP header has no {0} (or is not within the first 256 KiB)")]
    Missing(&'static str),
    #[error("the STEP file's schema is {0:?}, not an IFC schema")]
    NotIfcSchema(String),
}

/// Reads the STEP header at the start of `content`.
pub fn read_header(content: &[u8]) -> Result<StepHeader, NotIfc> {
    let head = &content[..content.len().min(MAX_HEADER_BYTES)];
    let text = String::from_utf8_lossy(head);
    let text = text.trim_start_matches('\u{feff}').trim_start();
    let Some(rest) = text.strip_prefix("ISO-10303-21;") else {
        return Err(NotIfc::NotStep);
    };
    let header_end = rest.find("ENDSEC;").ok_or(NotIfc::Missing("ENDSEC"))?;
    let header = &rest[..header_end];
    if !header.trim_start().starts_with("HEADER;") {
        return Err(NotIfc::Missing("HEADER section"));
    }
    let schema_args = entity_args(header, "FILE_SCHEMA").ok_or(NotIfc::Missing("FILE_SCHEMA"))?;
    let schema = match schema_args.first() {
        Some(Value::List(items)) => items.iter().find_map(Value::as_text),
        _ => None,
    }
    .ok_or(NotIfc::Missing("FILE_SCHEMA entry"))?;
    if !schema.to_ascii_uppercase().starts_with("IFC") {
        return Err(NotIfc::NotIfcSchema(schema));
    }
    let name_args = entity_args(header, "FILE_NAME").unwrap_or_default();
    Ok(StepHeader {
        schema,
        originating_system: name_args
            .get(5)
            .and_then(Value::as_text)
            .filter(|s| !s.is_empty()),
        preprocessor_version: name_args
            .get(4)
            .and_then(Value::as_text)
            .filter(|s| !s.is_empty()),
    })
}

#[derive(Debug, Clone, PartialEq)]
enum Value {
    Text(String),
    List(Vec<Value>),
    Other,
}

impl Value {
    fn as_text(&self) -> Option<String> {
        match self {
            Value::Text(s) => Some(s.clone()),
            _ => None,
        }
    }
}

/// The arguments of the header entity `name(...)`.
fn entity_args(header: &str, name: &str) -> Option<Vec<Value>> {
    let mut search = 0;
    while let Some(found) = header[search..].find(name) {
        let start = search + found;
        let after = header[start + name.len()..].trim_start();
        let before_ok = start == 0 || !header.as_bytes()[start - 1].is_ascii_alphanumeric();
        if before_ok && after.starts_with('(') {
            let mut p = Parser {
                s: after.as_bytes(),
                i: 0,
            };
            if let Some(Value::List(args)) = p.value() {
                return Some(args);
            }
            return None;
        }
        search = start + name.len();
    }
    None
}

struct Parser<'a> {
    s: &'a [u8],
    i: usize,
}

impl Parser<'_> {
    fn skip_ws(&mut self) {
        while self.i < self.s.len() && self.s[self.i].is_ascii_whitespace() {
            self.i += 1;
        }
    }

    fn value(&mut self) -> Option<Value> {
        self.skip_ws();
        match *self.s.get(self.i)? {
            b'(' => {
                self.i += 1;
                let mut items = Vec::new();
                loop {
                    self.skip_ws();
                    match *self.s.get(self.i)? {
                        b')' => {
                            self.i += 1;
                            return Some(Value::List(items));
                        }
                        b',' => self.i += 1,
                        _ => items.push(self.value()?),
                    }
                }
            }
            b'\'' => {
                self.i += 1;
                let mut raw = Vec::new();
                loop {
                    let c = *self.s.get(self.i)?;
                    self.i += 1;
                    if c == b'\'' {
                        if self.s.get(self.i) == Some(&b'\'') {
                            raw.push(b'\'');
                            self.i += 1;
                        } else {
                            return Some(Value::Text(decode_step_string(
                                &String::from_utf8_lossy(&raw),
                            )));
                        }
                    } else {
                        raw.push(c);
                    }
                }
            }
            _ => {
                // $, *, numbers, .ENUMS., typed values: skip to the next separator at this level.
                let mut depth = 0usize;
                while let Some(&c) = self.s.get(self.i) {
                    match c {
                        b'(' => depth += 1,
                        b')' if depth == 0 => break,
                        b')' => depth -= 1,
                        b',' if depth == 0 => break,
                        _ => {}
                    }
                    self.i += 1;
                }
                Some(Value::Other)
            }
        }
    }
}

/// Decodes STEP string escapes: `\\` (backslash), `\X\hh` (ISO 8859-1), `\X2\hhhh...\X0\`
/// (UTF-16) and `\S\c`; others are kept as written.
fn decode_step_string(s: &str) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(pos) = rest.find('\\') {
        out.push_str(&rest[..pos]);
        rest = &rest[pos..];
        if let Some(r) = rest.strip_prefix("\\\\") {
            out.push('\\');
            rest = r;
        } else if let Some(r) = rest.strip_prefix("\\X2\\") {
            let end = r.find("\\X0\\").unwrap_or(r.len());
            let hex = &r[..end];
            let units: Vec<u16> = (0..hex.len() / 4)
                .filter_map(|k| u16::from_str_radix(&hex[4 * k..4 * k + 4], 16).ok())
                .collect();
            out.push_str(&String::from_utf16_lossy(&units));
            rest = r.get(end + 4..).unwrap_or("");
        } else if let Some(r) = rest.strip_prefix("\\X\\") {
            match r.get(..2).and_then(|h| u8::from_str_radix(h, 16).ok()) {
                Some(b) => {
                    out.push(char::from(b));
                    rest = &r[2..];
                }
                None => {
                    out.push_str("\\X\\");
                    rest = r;
                }
            }
        } else if let Some(r) = rest.strip_prefix("\\S\\") {
            match r.chars().next() {
                Some(c) if (c as u32) < 0x80 => {
                    out.push(char::from_u32(c as u32 + 0x80).unwrap_or(c));
                    rest = &r[c.len_utf8()..];
                }
                _ => rest = r,
            }
        } else {
            out.push('\\');
            rest = &rest[1..];
        }
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER: &str = "ISO-10303-21;\nHEADER;FILE_DESCRIPTION(('ViewDefinition [CoordinationView]'),'2;1');\n\
        FILE_NAME('C:\\\\x\\\\M\\X2\\00FC\\X0\\ller.ifc','2016-12-21T17:54:06',('Architect'),('Office'),\
        'The EXPRESS Data Manager','ARCHICAD 20 (it''s)','The authorising person');\n\
        FILE_SCHEMA(('IFC4'));\nENDSEC;\nDATA;\n#1= IFCPERSON($);\nENDSEC;\nEND-ISO-10303-21;\n";

    #[test]
    fn reads_schema_and_originating_system() {
        let h = read_header(HEADER.as_bytes()).unwrap();
        assert_eq!(h.schema, "IFC4");
        assert_eq!(h.originating_system.as_deref(), Some("ARCHICAD 20 (it's)"));
        assert_eq!(
            h.preprocessor_version.as_deref(),
            Some("The EXPRESS Data Manager")
        );
    }

    #[test]
    fn decodes_escapes() {
        assert_eq!(decode_step_string("M\\X2\\00FC\\X0\\ller"), "Müller");
        assert_eq!(decode_step_string("a\\\\b"), "a\\b");
        assert_eq!(decode_step_string("\\X\\E4"), "ä");
    }

    #[test]
    fn refuses_what_is_not_ifc() {
        assert_eq!(read_header(b"PK\x03\x04zip"), Err(NotIfc::NotStep));
        assert_eq!(
            read_header(b"<?xml version='1.0'?><ifcXML/>"),
            Err(NotIfc::NotStep)
        );
        let ap214 = HEADER.replace("'IFC4'", "'AUTOMOTIVE_DESIGN'");
        assert!(matches!(
            read_header(ap214.as_bytes()),
            Err(NotIfc::NotIfcSchema(_))
        ));
        let cut = &HEADER[..40];
        assert!(matches!(
            read_header(cut.as_bytes()),
            Err(NotIfc::Missing(_))
        ));
    }
}
