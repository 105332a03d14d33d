//! Datagram authentication: HMAC-SHA256 over header and payload, truncated to 16 bytes, and
//! key derivation with HKDF-SHA256 (`docs/protocol.md`, section 4).

use hmac::{Hmac, Mac};
use sha2::Sha256;

/// Length of the MAC trailer in bytes.
pub const MAC_LEN: usize = 16;
/// Length of the pre-shared key in bytes.
pub const KEY_LEN: usize = 32;

type HmacSha256 = Hmac<Sha256>;

/// A 32-byte pre-shared key.
#[derive(Clone)]
pub struct Key([u8; KEY_LEN]);

impl Key {
    /// A key from its 32 bytes.
    #[must_use]
    pub const fn new(bytes: [u8; KEY_LEN]) -> Self {
        Key(bytes)
    }

    /// A key from the key-file format: 64 hexadecimal digits (either case), surrounding
    /// whitespace ignored.
    ///
    /// # Errors
    /// [`KeyError`] if the text is not exactly 64 hex digits.
    pub fn from_hex(text: &str) -> Result<Self, KeyError> {
        let t = text.trim().as_bytes();
        if t.len() != 2 * KEY_LEN {
            return Err(KeyError::Length);
        }
        let digit = |c: u8| match c {
            b'0'..=b'9' => Ok(c - b'0'),
            b'a'..=b'f' => Ok(c - b'a' + 10),
            b'A'..=b'F' => Ok(c - b'A' + 10),
            _ => Err(KeyError::NotHex),
        };
        let mut k = [0u8; KEY_LEN];
        for (b, pair) in k.iter_mut().zip(t.chunks_exact(2)) {
            if let [hi, lo] = pair {
                *b = (digit(*hi)? << 4) | digit(*lo)?;
            }
        }
        Ok(Key(k))
    }

    /// The 32-byte key HKDF-SHA256 (RFC 5869) derives from this one with `salt` and
    /// `info`: `PRK = HMAC(salt, self)`, `key = HMAC(PRK, info ‖ 0x01)`.
    #[must_use]
    pub fn derive(&self, salt: &[u8], info: &[u8]) -> Key {
        let mut okm = [0u8; KEY_LEN];
        // 32 bytes is one block of SHA-256 output, well inside HKDF's 255-block limit, so
        // expansion cannot fail.
        if hkdf::Hkdf::<Sha256>::new(Some(salt), &self.0)
            .expand(info, &mut okm)
            .is_err()
        {
            okm = [0; KEY_LEN];
        }
        Key(okm)
    }

    fn hmac(&self) -> HmacSha256 {
        // HMAC pads a short key with zeros to the block size; doing it here makes the
        // constructor infallible.
        let mut block = [0u8; 64];
        for (b, k) in block.iter_mut().zip(self.0.iter()) {
            *b = *k;
        }
        <HmacSha256 as hmac::digest::KeyInit>::new(&block.into())
    }

    /// The 16-byte tag for `data`: the first 16 bytes of HMAC-SHA256(key, data).
    #[must_use]
    pub fn tag(&self, data: &[u8]) -> [u8; MAC_LEN] {
        let mut mac = self.hmac();
        mac.update(data);
        let full = mac.finalize().into_bytes();
        let mut out = [0u8; MAC_LEN];
        for (o, b) in out.iter_mut().zip(full.iter()) {
            *o = *b;
        }
        out
    }

    /// `true` if `tag` is the tag of `data`, compared in constant time.
    #[must_use]
    pub fn verify(&self, data: &[u8], tag: &[u8]) -> bool {
        if tag.len() != MAC_LEN {
            return false;
        }
        let mut mac = self.hmac();
        mac.update(data);
        mac.verify_truncated_left(tag).is_ok()
    }
}

/// Why a key text was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    /// Not 64 characters once surrounding whitespace is removed.
    #[error("key must be 64 hexadecimal digits (32 bytes)")]
    Length,
    /// A character is not a hexadecimal digit.
    #[error("key contains a character that is not a hexadecimal digit")]
    NotHex,
}

impl core::fmt::Debug for Key {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("Key(..)")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_from_hex() {
        let text = "  000102030405060708090a0b0c0d0e0f101112131415161718191A1B1C1D1E1F\n";
        let key = Key::from_hex(text).unwrap();
        let expected = Key::new(core::array::from_fn(|i| i as u8));
        assert_eq!(key.tag(b"x"), expected.tag(b"x"));
        assert!(matches!(
            Key::from_hex(&text.trim()[1..]),
            Err(KeyError::Length)
        ));
        let bad = text.replace('A', "g");
        assert!(matches!(Key::from_hex(&bad), Err(KeyError::NotHex)));
    }

    #[test]
    fn derive_is_hkdf_extract_then_expand() {
        // RFC 5869 with one output block, written out with HMAC: PRK = HMAC(salt, IKM),
        // OKM = HMAC(PRK, info ‖ 0x01). (A 13-byte HMAC key is the same key zero-padded.)
        let mut ikm = [0u8; 32];
        ikm[..22].fill(0x0b);
        let salt: [u8; 13] = core::array::from_fn(|i| i as u8);
        let info: [u8; 10] = core::array::from_fn(|i| 0xf0 + i as u8);
        let k = Key::new(ikm).derive(&salt, &info);
        let prk = Key::new({
            let t = Key::new({
                let mut s = [0u8; 32];
                s[..13].copy_from_slice(&salt);
                s
            });
            // HMAC(salt, IKM) as a full 32-byte tag.
            let mut mac = t.hmac();
            mac.update(&ikm);
            mac.finalize().into_bytes().into()
        });
        let mut mac = prk.hmac();
        mac.update(&info);
        mac.update(&[1]);
        let expected: [u8; 32] = mac.finalize().into_bytes().into();
        assert_eq!(k.0, expected);
    }

    #[test]
    fn rfc4231_case_2_truncated() {
        // RFC 4231 test case 2: key "Jefe" (zero-padded to 32 bytes gives the same HMAC).
        let mut k = [0u8; 32];
        k[..4].copy_from_slice(b"Jefe");
        let key = Key::new(k);
        let tag = key.tag(b"what do ya want for nothing?");
        assert_eq!(
            tag,
            [
                0x5b, 0xdc, 0xc1, 0x46, 0xbf, 0x60, 0x75, 0x4e, 0x6a, 0x04, 0x24, 0x26, 0x08, 0x95,
                0x75, 0xc7
            ]
        );
        assert!(key.verify(b"what do ya want for nothing?", &tag));
        let mut bad = tag;
        bad[15] ^= 1;
        assert!(!key.verify(b"what do ya want for nothing?", &bad));
        assert!(!key.verify(b"what do ya want for nothing?", &tag[..15]));
    }
}
