"""How files are spelled: one reader and one writer module per encoding.

VRML97 and X3D ClassicVRML (``vrml_reader``, one grammar), X3D XML (``x3d_reader``,
``x3d_writer`` with ``x3d_nodes`` for any scene node), X3D ClassicVRML (``classic_writer``),
X3D JSON (``json_reader``, ``json_writer``), USD (``usd_writer``), with their number formatting
(``numfmt``) and ``--inline embed`` (``inline``). The VRML and X3D XML readers take text and return
the scene graph (:mod:`hanim_tools.scene`); the JSON reader takes text and returns the X3D XML it
spells (which the XML reader reads); writers take the model (or, for ClassicVRML and JSON, the XML
the X3D writer made) and return bytes. Which reader and writer a file gets is the scenes' registry's
(:data:`hanim_tools.files.SCENES`); only :mod:`hanim_tools.files` opens paths.
"""
