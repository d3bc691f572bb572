//! Large values pulled in bounded pieces, for receivers on slow links.
//!
//! A put of a large value through a Zenoh router is pushed to every subscriber in turn
//! (zenoh#2585): a subscriber on a slow link (a robot on Wi-Fi) holds the router's forwarding of
//! that message, and with blocking congestion control the publisher behind it, for as long as the
//! slow link takes to carry it (7.8 MB at 20 Mbit/s: 3 s per broadcast). Dropping instead never
//! delivers a message larger than the link's queue. So a slow receiver does not subscribe: it asks
//! for the newest value's tag and length (`<key>/head`), then pulls it a piece at a time
//! (`<key>/<tag>/<offset>/<len>`), at most a few pieces in flight. The router then never holds
//! more than those pieces for it, and the server's link is never waited on.
//!
//! The server keeps the last few values, so a pull started on one finishes on it even when newer
//! ones come meanwhile.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

/// Largest piece a server hands out (the puller's `len` is capped to it).
pub const MAX_PIECE: usize = 1 << 20;

/// The last `keep` values, newest last, each under a tag.
pub struct ChunkStore {
    keep: usize,
    values: Mutex<VecDeque<(String, Arc<Vec<u8>>)>>,
}

/// What a query asks: the newest value's head, or a piece of a tagged one.
#[derive(Debug, PartialEq, Eq)]
pub enum Ask<'a> {
    Head,
    Piece { tag: &'a str, offset: usize, len: usize },
}

/// Parses the part of a query's key after the served key (`head` or `TAG/OFFSET/LEN`).
pub fn parse_ask(rest: &str) -> Option<Ask<'_>> {
    if rest == "head" {
        return Some(Ask::Head);
    }
    let mut it = rest.split('/');
    let (tag, offset, len) = (it.next()?, it.next()?.parse().ok()?, it.next()?.parse().ok()?);
    if it.next().is_some() || tag.is_empty() {
        return None;
    }
    Some(Ask::Piece { tag, offset, len })
}

/// The key suffix a head reply is put on: `TAG/LEN`.
pub fn head_reply(tag: &str, len: usize) -> String {
    format!("{tag}/{len}")
}

/// Reads a head reply's suffix back: (tag, length).
pub fn parse_head_reply(rest: &str) -> Option<(String, usize)> {
    let (tag, len) = rest.rsplit_once('/')?;
    Some((tag.to_string(), len.parse().ok()?)).filter(|(t, _)| !t.is_empty() && !t.contains('/'))
}

impl ChunkStore {
    pub fn new(keep: usize) -> ChunkStore {
        ChunkStore { keep: keep.max(1), values: Mutex::new(VecDeque::new()) }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, VecDeque<(String, Arc<Vec<u8>>)>> {
        self.values.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Serves `bytes` under `tag` (a key chunk: no `/`, `*`, `$`, `?`, `#`), the newest from now.
    pub fn set(&self, tag: &str, bytes: Arc<Vec<u8>>) {
        assert!(!tag.is_empty() && !tag.contains(['/', '*', '$', '?', '#']), "tag {tag:?}");
        let mut v = self.lock();
        v.retain(|(t, _)| t != tag);
        v.push_back((tag.to_string(), bytes));
        while v.len() > self.keep {
            v.pop_front();
        }
    }

    /// The newest value's tag and length.
    pub fn head(&self) -> Option<(String, usize)> {
        self.lock().back().map(|(t, b)| (t.clone(), b.len()))
    }

    /// Bytes `offset..offset+len` (clipped to the value and to `MAX_PIECE`) of the value under
    /// `tag`; none when that value is no longer kept or `offset` is past its end.
    pub fn piece(&self, tag: &str, offset: usize, len: usize) -> Option<Vec<u8>> {
        let v = self.lock();
        let (_, b) = v.iter().find(|(t, _)| t == tag)?;
        if offset >= b.len() {
            return None;
        }
        let end = offset + len.min(MAX_PIECE).min(b.len() - offset);
        Some(b[offset..end].to_vec())
    }
}

/// The pieces a pull of `total` bytes asks for, `piece` bytes each (the last one shorter).
pub fn plan(total: usize, piece: usize) -> impl Iterator<Item = (usize, usize)> {
    let piece = piece.clamp(1, MAX_PIECE);
    (0..total.div_ceil(piece)).map(move |i| (i * piece, piece.min(total - i * piece)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn asks_parse_and_odd_ones_are_refused() {
        assert_eq!(parse_ask("head"), Some(Ask::Head));
        assert_eq!(parse_ask("1-7/65536/32768"), Some(Ask::Piece { tag: "1-7", offset: 65536, len: 32768 }));
        for bad in ["", "1-7", "1-7/3", "1-7/x/3", "1-7/3/4/5", "/3/4", "1-7/-1/3", "head/1"] {
            assert_eq!(parse_ask(bad), None, "{bad:?}");
        }
        assert_eq!(parse_head_reply(&head_reply("9-12", 7_800_000)), Some(("9-12".into(), 7_800_000)));
        assert_eq!(parse_head_reply("x"), None);
        assert_eq!(parse_head_reply("/5"), None);
    }

    #[test]
    fn a_store_keeps_the_last_values_and_serves_their_pieces() {
        let s = ChunkStore::new(2);
        assert_eq!(s.head(), None);
        let v: Vec<u8> = (0..=255).collect();
        s.set("a", Arc::new(v.clone()));
        s.set("b", Arc::new(vec![1, 2, 3]));
        assert_eq!(s.head(), Some(("b".into(), 3)));
        assert_eq!(s.piece("a", 250, 100).unwrap(), v[250..].to_vec(), "clipped to the value");
        assert_eq!(s.piece("a", 256, 1), None, "past the end");
        s.set("c", Arc::new(vec![9]));
        assert_eq!(s.piece("a", 0, 1), None, "only the last two are kept");
        assert_eq!(s.piece("b", 1, 5).unwrap(), vec![2, 3]);
        // Pieces planned for a pull put the value back together exactly.
        let s2 = ChunkStore::new(1);
        s2.set("a", Arc::new(v.clone()));
        let back: Vec<u8> = plan(v.len(), 100).flat_map(|(o, l)| s2.piece("a", o, l).unwrap()).collect();
        assert_eq!(back, v);
        assert_eq!(plan(0, 10).count(), 0);
        assert_eq!(plan(10, 0).count(), 10, "a zero piece size is one byte, not a hang");
    }
}
