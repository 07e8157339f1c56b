//! Times as a person gives them on the command line: `2026-12-18T14:35`
//! (this machine's time zone), `2026-12-18` (its midnight),
//! `2026-12-18T14:35:02+01:00`, `2h` / `30m` / `1d` / `90s` (that long
//! ago), or ms since the Unix epoch (what `--json` prints).

use jiff::tz::TimeZone;

/// `text` as ms since the Unix epoch, `now_unix_ms` being now and `zone`
/// the zone a time without an offset is in.
pub fn parse_in(text: &str, now_unix_ms: u64, zone: &TimeZone) -> Result<u64, String> {
    let text = text.trim();
    let help = || {
        format!(
            "{text:?} is not a time: write 2026-12-18T14:35 (local time), 2026-12-18, 2026-12-18T14:35:02+01:00, 2h (ago; also s, m, d) or ms since the Unix epoch"
        )
    };
    if !text.is_empty() && text.bytes().all(|b| b.is_ascii_digit()) {
        return text.parse().map_err(|_| help());
    }
    if let Some(unit) = text.chars().last()
        && let Some(seconds) = match unit {
            's' => Some(1),
            'm' => Some(60),
            'h' => Some(3600),
            'd' => Some(86_400),
            _ => None,
        }
        && let Ok(count) = text[..text.len() - 1].parse::<u64>()
    {
        return Ok(now_unix_ms.saturating_sub(count.saturating_mul(seconds * 1000)));
    }
    if let Ok(at) = text.parse::<jiff::Timestamp>() {
        return u64::try_from(at.as_millisecond()).map_err(|_| help());
    }
    let civil = text
        .parse::<jiff::civil::DateTime>()
        .or_else(|_| {
            text.parse::<jiff::civil::Date>()
                .map(|d| d.to_datetime(jiff::civil::Time::midnight()))
        })
        .map_err(|_| help())?;
    let at = civil.to_zoned(zone.clone()).map_err(|_| help())?;
    u64::try_from(at.timestamp().as_millisecond()).map_err(|_| help())
}

/// [`parse_in`] now, in this machine's time zone: for clap.
pub fn parse(text: &str) -> Result<u64, String> {
    let zone = TimeZone::try_system().unwrap_or(TimeZone::UTC);
    parse_in(text, vtp_auth::now_unix_ms(), &zone)
}

#[cfg(test)]
mod tests {
    use super::*;
    use jiff::tz::Offset;

    const NOW: u64 = 1_797_602_046_632; // 2026-12-18T13:54:06.632Z

    #[test]
    fn every_written_form_reads() {
        let plus_one = TimeZone::fixed(Offset::constant(1));
        let read = |text| parse_in(text, NOW, &plus_one).unwrap();
        assert_eq!(read("1797602046632"), NOW);
        assert_eq!(read("2h"), NOW - 7_200_000);
        assert_eq!(read("90s"), NOW - 90_000);
        assert_eq!(read("1d"), NOW - 86_400_000);
        // Local 14:54:06 at +01:00 is 13:54:06 UTC.
        assert_eq!(read("2026-12-18T14:54:06"), NOW - 632);
        assert_eq!(read("2026-12-18T14:54:06+01:00"), NOW - 632);
        assert_eq!(read("2026-12-18T13:54:06Z"), NOW - 632);
        assert_eq!(read("2026-12-18"), read("2026-12-18T00:00:00"));
    }

    #[test]
    fn anything_else_says_how_to_write_it() {
        let error = parse_in("yesterday", NOW, &TimeZone::UTC).unwrap_err();
        assert!(
            error.contains("2026-12-18T14:35") && error.contains("2h"),
            "{error}"
        );
        assert!(parse_in("", NOW, &TimeZone::UTC).is_err());
        assert!(parse_in("5x", NOW, &TimeZone::UTC).is_err());
    }
}
