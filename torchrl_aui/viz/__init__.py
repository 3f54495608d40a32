"""Pictures: episode videos (:mod:`.video`), plans drawn against reality (:mod:`.plans`) and learning curves (:mod:`.curves`).

This layer draws what the experiments recorded; it imports only
:mod:`torchrl_aui.keys` and loads matplotlib, PIL and the video writers when
a picture is drawn.
"""
