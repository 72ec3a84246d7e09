"""The params: one TOML reader (:mod:`.params`), one :class:`~.fields.Spec` per field
(:mod:`.fields`, :mod:`.response`, :mod:`.airframe`), and the text generated from them
(:mod:`.text`: ``--help-params``, the template, ``--check``)."""
