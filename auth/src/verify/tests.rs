use super::*;

#[test]
fn a_full_cache_raises_its_floor_instead_of_forgetting_silently() {
    let mut cache = NonceCache::default();
    let now = 10_000_000;
    for index in 0..MAX_REMEMBERED_NONCES as u64 {
        let mut nonce = [0u8; NONCE_LEN];
        nonce[..8].copy_from_slice(&index.to_le_bytes());
        cache.admits(&nonce, now + index).unwrap();
        cache.remember(nonce, now + index, now);
    }
    assert_eq!(cache.len(), MAX_REMEMBERED_NONCES);
    // One more: the oldest (signed at `now`) is forgotten, and so is
    // anything signed at or before it.
    let newest = [0xff; NONCE_LEN];
    cache.remember(newest, now + 1_000_000, now);
    assert_eq!(cache.len(), MAX_REMEMBERED_NONCES);
    let mut forgotten = [0u8; NONCE_LEN];
    forgotten[..8].copy_from_slice(&0u64.to_le_bytes());
    assert_eq!(cache.admits(&forgotten, now), Err(AuthError::Replayed));
    assert_eq!(
        cache.admits(&[0xee; NONCE_LEN], now),
        Err(AuthError::Replayed)
    );
    cache.admits(&[0xee; NONCE_LEN], now + 2_000_000).unwrap();
    assert_eq!(cache.admits(&newest, now + 5), Err(AuthError::Replayed));
}

#[test]
fn nonces_older_than_the_window_are_forgotten() {
    let mut cache = NonceCache::default();
    cache.remember([1; NONCE_LEN], 1_000, 1_000);
    cache.remember([2; NONCE_LEN], 2_000, 2_000);
    assert_eq!(cache.len(), 2);
    let later = 2_000 + REPLAY_WINDOW_MS + 1;
    cache.remember([3; NONCE_LEN], later, later);
    // Both fell out of the window (the verifier refuses them by time).
    assert_eq!(cache.len(), 1);
    assert_eq!(cache.floor_unix_ms, 0);
}
