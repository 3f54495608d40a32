"""Pictures and reports: episode videos (:mod:`.video`), plans drawn against reality (:mod:`.plans`), learning
curves (:mod:`.curves`), the reports' markdown tables (:mod:`.tables`) and the one figure style (:mod:`.style`).

This layer draws what the experiments recorded; it imports only
:mod:`torchrl_aui.keys` and loads matplotlib, PIL and the video writers when
a picture is drawn.
"""
