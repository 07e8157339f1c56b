//! Zenoh's errors as one sentence that says what to check. Zenoh's own
//! text names Rust types (`[Single(tcp/...)]`, `Message { msg: ... }`) and
//! the source file it came from; a person needs what failed, where, and
//! what to do. Also lists as a sentence has them ([`list`]), not as Rust
//! prints a `Vec`.

/// `[196, 12, 64]` as a person reads it: `196, 12 and 64`; `none` for an
/// empty list.
pub fn list<T: std::fmt::Display>(items: &[T]) -> String {
    let items: Vec<String> = items.iter().map(T::to_string).collect();
    match items.split_last() {
        Some((last, [])) => last.clone(),
        Some((last, rest)) => format!("{} and {last}", rest.join(", ")),
        None => "none".into(),
    }
}

/// Why a session did not open, in words.
pub fn open_failure(raw: &str) -> String {
    let text = strip_location(raw);
    if let Some(rest) = text.split("Unable to connect to any of [").nth(1) {
        let endpoints = endpoints_in(rest.split(']').next().unwrap_or(""));
        return format!(
            "nothing answers at {endpoints}: check that the router (or the service this connects to) is running there, that the address and port are right, and that no firewall is in the way"
        );
    }
    if text.contains("Address already in use") {
        // "... bound to tcp/127.0.0.1:22: [127.0.0.1:22: Address ...".
        let endpoint = text
            .split("bound to ")
            .nth(1)
            .and_then(|rest| rest.split(": ").next())
            .map(str::to_owned);
        return match endpoint {
            Some(endpoint) => format!(
                "{endpoint} is in use by another program (another vtp service?): stop it or --listen on another port"
            ),
            None => "the listen address is in use by another program: stop it or --listen on another port".into(),
        };
    }
    if text.contains("Can not create a new") && text.contains("listener") {
        return format!(
            "cannot listen where asked ({}): check that the address belongs to this machine",
            first_line(&text)
        );
    }
    if text.to_ascii_lowercase().contains("certificate") || text.contains("tls") {
        return format!(
            "the TLS handshake failed ({}): check that --identity is a bundle of this fleet's authority and that the endpoint's host name is the one the router's certificate was issued for",
            first_line(&text)
        );
    }
    format!(
        "{}: check the --listen and --connect endpoints",
        first_line(&text)
    )
}

/// Why a Zenoh configuration file was not taken, in words.
pub fn config_failure(raw: &str) -> String {
    let text = strip_location(raw);
    // JSON5 syntax (pest): " --> LINE:COLUMN ... = expected ...".
    if let Some(position) = text.split("--> ").nth(1) {
        let position = position.split_whitespace().next().unwrap_or("");
        let (line, column) = position.split_once(':').unwrap_or((position, "?"));
        let expected = text
            .lines()
            .find_map(|l| l.trim_start().strip_prefix("= "))
            .unwrap_or("a JSON5 value");
        return format!("not valid JSON5 at line {line}, column {column}: {expected}");
    }
    // serde: `Message { msg: "...", location: Some(Location { line: L, column: C }) }`.
    if let Some(rest) = text.split("msg: \"").nth(1) {
        let message = rest.split("\", location").next().unwrap_or(rest);
        let at = |field: &str| {
            text.split(&format!("{field}: "))
                .nth(1)
                .and_then(|r| r.split(|c: char| !c.is_ascii_digit()).next())
                .map(str::to_owned)
        };
        return match (at("line"), at("column")) {
            (Some(line), Some(column)) => format!("line {line}, column {column}: {message}"),
            _ => message.to_owned(),
        };
    }
    first_line(&text).to_owned()
}

/// `[Single(tcp/a:1), Single(quic/b:2)]`'s endpoints, comma separated.
fn endpoints_in(list: &str) -> String {
    let endpoints: Vec<&str> = list
        .split(',')
        .map(|item| {
            item.trim()
                .trim_start_matches("Single(")
                .trim_start_matches("Multiple(")
                .trim_end_matches(')')
        })
        .filter(|item| !item.is_empty())
        .collect();
    if endpoints.is_empty() {
        "the endpoints given".into()
    } else {
        endpoints.join(", ")
    }
}

/// The text without Zenoh's ` at /path/file.rs:N.` source locations.
fn strip_location(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(at) = rest.find(" at /") {
        out.push_str(&rest[..at]);
        let tail = &rest[at + 5..];
        // The location runs to the end of its line.
        rest = tail.find('\n').map_or("", |end| &tail[end..]);
    }
    out.push_str(rest);
    out
}

fn first_line(text: &str) -> &str {
    text.lines()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .unwrap_or(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_read_as_a_sentence() {
        assert_eq!(list(&[196, 12, 64]), "196, 12 and 64");
        assert_eq!(list(&[4, 5]), "4 and 5");
        assert_eq!(list(&["cell-1"]), "cell-1");
        assert_eq!(list::<u64>(&[]), "none");
    }

    #[test]
    fn nothing_at_the_endpoint_says_what_to_check() {
        let said = open_failure(
            "Unable to connect to any of [Single(tcp/127.0.0.1:1)]! at /root/.cargo/registry/src/x/zenoh-1.10.2/src/net/runtime/orchestrator.rs:447.",
        );
        assert!(
            said.starts_with("nothing answers at tcp/127.0.0.1:1:"),
            "{said}"
        );
        assert!(!said.contains("Single") && !said.contains(".rs"), "{said}");
    }

    #[test]
    fn a_port_in_use_is_named() {
        let said = open_failure(
            "Can not create a new TCP listener bound to tcp/127.0.0.1:22: [127.0.0.1:22: Address already in use (os error 98) at /root/x.rs:1.",
        );
        assert!(said.starts_with("tcp/127.0.0.1:22 is in use"), "{said}");
    }

    #[test]
    fn a_json5_syntax_error_gives_its_place() {
        let said = config_failure(
            " --> 1:1\n  |\n1 | { bad json\n  | ^---\n  |\n  = expected array, boolean, null, number, object, or string at /root/.cargo/x/lib.rs:1486.",
        );
        assert_eq!(
            said,
            "not valid JSON5 at line 1, column 1: expected array, boolean, null, number, object, or string"
        );
    }

    #[test]
    fn a_wrong_value_gives_its_place_without_rust_types() {
        let said = config_failure(
            "JSON error: Message { msg: \"unknown variant `nope`, expected one of `router`, `peer`, `client`\", location: Some(Location { line: 1, column: 9 }) } at /root/x/lib.rs:1484.",
        );
        assert_eq!(
            said,
            "line 1, column 9: unknown variant `nope`, expected one of `router`, `peer`, `client`"
        );
    }

    #[test]
    fn anything_else_keeps_its_first_line_without_the_source_file() {
        assert_eq!(
            open_failure("something new at /root/a.rs:3.\nmore"),
            "something new: check the --listen and --connect endpoints"
        );
    }
}
