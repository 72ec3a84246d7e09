"""The params: one TOML reader (:mod:`.params`), one :class:`~.spec.Spec` type and checker
(:mod:`.spec`) for every field of every table (:mod:`.fields`, :mod:`.response`,
:mod:`.airframe`), and the text generated from them (:mod:`.text`: ``--help-params``, the
template, ``--check``)."""
