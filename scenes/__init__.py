"""Files shipped with sdfrender, imported as ``sdfrender_scenes``: camera rigs (``rigs/``), the shipped
default experiment (``default/``) and CC0 meshes (``meshes/cc0/``). No code; the package lets a wheel
carry them."""
