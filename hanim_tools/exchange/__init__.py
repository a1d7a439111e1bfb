"""How files are spelled: one reader and one writer module per encoding.

VRML97 and X3D ClassicVRML (``vrml_reader``, one grammar), X3D XML (``x3d_reader``,
``x3d_writer`` with ``x3d_nodes`` for any scene node), X3D ClassicVRML (``classic_writer``),
X3D JSON (``json_reader``, ``json_writer``), USD (``usd_writer``), with their number formatting
(``numfmt``) and ``--inline embed`` (``inline``). Readers take text and return the scene graph
(:mod:`hanim_tools.scene`); writers take the model and return bytes. Only
:mod:`hanim_tools.files` opens paths.
"""
