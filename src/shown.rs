//! What riskcert shows of a client's text in an answer or a log line: at most so many
//! characters, marked where cut, so that no message takes the size of the request.

/// At most `max` characters of `s`, with `…` where it was cut.
pub fn clipped(s: &str, max: usize) -> String {
    clipped_chars(s.chars(), max)
}

/// At most `max` of `chars`, with `…` where it was cut.
pub fn clipped_chars(chars: impl Iterator<Item = char>, max: usize) -> String {
    let mut chars = chars.peekable();
    let mut out: String = chars.by_ref().take(max).collect();
    if chars.peek().is_some() {
        out.push('…');
    }
    out
}
