"""Characters: the folder format and ``character.toml`` (:mod:`.character`), the compositor
that draws a mouth track (:mod:`.compositor`), Character Animator PSD import
(:mod:`.psd_import`), plots and contact sheets (:mod:`.plot`), the shipped art's generator
(:mod:`.art`) and the ``character`` commands (:mod:`.cli`)."""
