//! A ChaCha8 stream as text: its seed in hex and its word position (with the stream number
//! where it is not 0), for checkpoints' metadata and the in-process trainer's resume points.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

pub fn seed_hex(rng: &ChaCha8Rng) -> String {
    rng.get_seed().iter().map(|b| format!("{b:02x}")).collect()
}

/// The 32 seed bytes of [`seed_hex`]'s text; `None` for anything else.
pub fn parse_seed_hex(s: &str) -> Option<[u8; 32]> {
    if s.len() != 64 {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(s.get(2 * i..2 * i + 2)?, 16).ok()?;
    }
    Some(out)
}

/// Where a stream stands, serialisable.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RngState {
    pub seed: String,
    pub stream: u64,
    /// A u128 as text (JSON numbers stop at 64 bits).
    pub word_pos: String,
}

impl RngState {
    pub fn of(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: seed_hex(rng),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    /// The stream exactly where [`RngState::of`] found it; `None` for malformed text.
    pub fn restore(&self) -> Option<ChaCha8Rng> {
        let mut rng = ChaCha8Rng::from_seed(parse_seed_hex(&self.seed)?);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos.parse().ok()?);
        Some(rng)
    }
}

#[cfg(test)]
mod tests {
    use rand::Rng;

    #[test]
    fn a_restored_stream_continues_where_it_was() {
        let mut a = <super::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(7);
        a.set_stream(3);
        let _: [u64; 5] = a.random();
        let mut b = super::RngState::of(&a).restore().unwrap();
        assert_eq!(a.random::<u64>(), b.random::<u64>());
        assert!(super::parse_seed_hex("zz").is_none());
    }
}
