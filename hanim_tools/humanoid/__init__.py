"""What a humanoid is: the H-Anim model (``model``), its extraction from a scene graph
(``extract``), the thesis's rebase (``rebase``) and primitive tessellation (``primitives``).
Pure numpy over the scene graph; no reader, writer or path in here."""
