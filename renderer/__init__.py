"""renderer: headless EGL/OSMesa rendering of joint positions and meshes into videos, stills and pages.

Knows nothing of flowcore: it draws arrays (positions [T, J, 3] in centimetres, Y up; parents [J]).
"""
