"""Signing keys: files, environment, precedence and errors (shared by the companion and sim-plant)."""
import pytest

from blf_companion.signing import KEY_FILE_ENV, KEY_HEX_ENV, SigningKeyError, load_signing_key

KEY = bytes(range(32))


def test_signing_key_sources_and_precedence(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hex_file = tmp_path / "hex.key"
    hex_file.write_text(bytes(reversed(KEY)).hex() + "\n")
    assert load_signing_key(raw, environ={}) == KEY
    assert load_signing_key(hex_file, environ={}) == bytes(reversed(KEY))
    assert load_signing_key(None, environ={KEY_FILE_ENV: str(raw)}) == KEY
    assert load_signing_key(None, environ={KEY_HEX_ENV: KEY.hex()}) == KEY
    assert load_signing_key(raw, environ={KEY_HEX_ENV: bytes(32).hex()}) == KEY      # the path wins
    assert load_signing_key(None, environ={}) is None


def test_bad_keys_are_refused_with_the_reason(tmp_path):
    short = tmp_path / "short.key"
    short.write_text("abcd")
    with pytest.raises(SigningKeyError, match="64 hex digits"):
        load_signing_key(short, environ={})
    with pytest.raises(SigningKeyError, match="64 hex digits"):
        load_signing_key(None, environ={KEY_HEX_ENV: "abcd"})
    with pytest.raises(SigningKeyError, match="missing.key"):
        load_signing_key(tmp_path / "missing.key", environ={})
