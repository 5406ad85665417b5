import pytest

from contextvla.text import ByteTokenizer, WordTokenizer, make_tokenizer, tokenize_prompts


def test_prompts_are_padded_to_the_longest_and_never_truncated():
    tok = ByteTokenizer()
    ids, valid = tokenize_prompts(tok, ["ab", "abcd"], max_len=10)
    assert ids.shape == (2, 6)  # bos + 4 bytes + newline
    assert valid.sum(1).tolist() == [4, 6]
    assert ids[0, 0] == tok.bos_id and ids[0, 4] == tok.pad_id
    with pytest.raises(ValueError, match=r"task\[1\] is 8 tokens long .* max_text_len=7"):
        tokenize_prompts(tok, ["a", "abcdef"], max_len=7)


def test_word_tokenizer_is_compact_deterministic_and_in_range():
    tok = make_tokenizer("words")
    assert isinstance(tok, WordTokenizer)
    text = "move the cube from the red plate to the blue plate, then back to the red plate, then stop"
    ids = tok.encode(text)
    assert len(ids) == 21 and ids == WordTokenizer().encode(text.upper())
    assert all(tok.offset <= i < tok.vocab_size for i in ids)
    assert ids[1] == ids[4]  # "the" always maps to the same id
