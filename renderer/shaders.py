"""GLSL 330 core sources. Colours are given in sRGB and lit in linear space."""

def variant(src: str, **defines: bool) -> str:
    """Insert `#define NAME` lines after `#version`: llvmpipe executes both sides of uniform
    branches, so features are compiled in or out instead of switched by uniforms."""
    src = src.lstrip()
    head, rest = src.split("\n", 1) if src.startswith("#version") else ("#version 330", src)
    lines = "".join(f"#define {k.upper()} 1\n" for k, on in sorted(defines.items()) if on)
    return f"{head}\n{lines}{rest}"


COMMON = """
// gamma 2.0 instead of the sRGB curve: two multiplies instead of pow (llvmpipe shades every sample)
vec3 to_lin(vec3 c) { return c * c; }
vec3 to_srgb(vec3 c) { return sqrt(max(c, vec3(0.0))); }

uniform sampler2DShadow u_shadow_map;
uniform mat4 u_light_vp;
uniform float u_shadow_strength;
uniform float u_shadow_texel;     // 1 / shadow map size
uniform float u_normal_bias;      // cm
uniform vec3 u_eye;
uniform vec3 u_bg;                // background (fog) colour, sRGB
uniform float u_fog_k;            // 0 = no fog

float shadow_at(vec3 p, vec3 n) {
#ifndef SHADOWS
    return 1.0;
#else
    vec4 lp = u_light_vp * vec4(p + n * u_normal_bias, 1.0);
    vec3 c = lp.xyz / lp.w * 0.5 + 0.5;
    if (c.x < 0.0 || c.y < 0.0 || c.x > 1.0 || c.y > 1.0 || c.z > 1.0) return 1.0;
#ifdef SOFT_SHADOWS
    // 2x2 taps of hardware 2x2 PCF, one texel apart: a 4x4-texel penumbra, no noise (deterministic);
    // texture fetches are the expensive part on llvmpipe, so four rather than nine.
    vec2 o = vec2(u_shadow_texel);
    float z = c.z - 0.0008;
    return 0.25 * (texture(u_shadow_map, vec3(c.xy + vec2(-o.x, -o.y), z)) + texture(u_shadow_map, vec3(c.xy + vec2(o.x, -o.y), z))
                 + texture(u_shadow_map, vec3(c.xy + vec2(-o.x, o.y), z)) + texture(u_shadow_map, vec3(c.xy + vec2(o.x, o.y), z)));
#else
    // one tap of hardware 2x2 PCF: enough on curved bodies (the floor uses the soft variant)
    return texture(u_shadow_map, vec3(c.xy, c.z - 0.0008));
#endif
#endif
}

vec3 apply_fog(vec3 lin_col, vec3 world) {
#ifdef FOG
    float d = length(world - u_eye) * u_fog_k;
    return mix(lin_col, to_lin(u_bg), 1.0 - exp(-d * d));
#else
    return lin_col;
#endif
}
"""

INSTANCED_VS = """
#version 330
in vec4 in_vert;        // unit-sphere point xyz, w = 1 for the upper (extended) cap
in mat4 i_model;        // columns: x, y, z axes scaled by the radii; start point
in vec4 i_color;
in vec4 i_extra;        // x = length along local z (cm), y = emissive
uniform mat4 u_view_proj;
out vec3 v_world;
out vec3 v_normal;
out vec4 v_color;
out float v_emissive;
void main() {
    vec3 c0 = i_model[0].xyz, c1 = i_model[1].xyz, c2 = i_model[2].xyz;
    float l2 = dot(c2, c2);
    vec3 axis = l2 > 0.0 ? c2 * inversesqrt(l2) : vec3(0.0);
    vec3 w = (i_model * vec4(in_vert.xyz, 1.0)).xyz + in_vert.w * i_extra.x * axis;
    // inverse-transpose of (orthogonal axes x scales): columns divided by their squared length
    vec3 n = in_vert.xyz;
    v_normal = c0 * (n.x / max(dot(c0, c0), 1e-20)) + c1 * (n.y / max(dot(c1, c1), 1e-20))
             + c2 * (n.z / max(l2, 1e-20));
    v_world = w;
    v_color = i_color;
    v_emissive = i_extra.y;
    gl_Position = u_view_proj * vec4(w, 1.0);
}
"""

LIT_FS = """
#version 330
in vec3 v_world;
in vec3 v_normal;
in vec4 v_color;
in float v_emissive;
uniform vec3 u_light_dir;   // unit, towards the light
out vec4 f_color;
""" + COMMON + """
void main() {
#ifdef FLAT
    f_color = v_color;
#else
    vec3 n = normalize(v_normal);
    vec3 V = normalize(u_eye - v_world);
    vec3 L = u_light_dir;
    float sh = mix(1.0 - u_shadow_strength, 1.0, shadow_at(v_world, n));
    vec3 base = to_lin(v_color.rgb);
    float ndl = max(dot(n, L), 0.0);
    // soft lighting: sky/ground hemisphere ambient + warm key light + faint fill and rim
    vec3 hemi = mix(vec3(0.20, 0.19, 0.18), vec3(0.42, 0.45, 0.52), 0.5 + 0.5 * n.y);
    float fill = 0.18 * max(dot(n, normalize(vec3(-L.x, 0.3, -L.z))), 0.0);
    vec3 H = normalize(L + V);
    float x = max(dot(n, H), 0.0);
    float x2 = x * x, x4 = x2 * x2, x8 = x4 * x4, x16 = x8 * x8;
    float spec = 0.16 * x16 * x16 * x16 * sh;     // x^48 by squaring (pow is slow on llvmpipe)
    float r = 1.0 - max(dot(n, V), 0.0);
    float rim = 0.10 * r * r * r;
    vec3 col = base * (hemi + fill + vec3(1.0, 0.97, 0.92) * 0.95 * ndl * sh)
             + vec3(spec + rim) + base * v_emissive;
    col = apply_fog(col, v_world);
    float alpha = v_color.a;
#ifdef EDGE_AA
    // analytic silhouette anti-aliasing: n.v falls to 0 at a smooth body's outline, so the last
    // pixel ring fades out (instances are drawn back to front, so what is behind shows through)
    float ndv = dot(n, V);
    alpha *= clamp(ndv / max(fwidth(ndv), 1e-4), 0.0, 1.0);
#endif
    f_color = vec4(to_srgb(col), alpha);
#endif
}
"""

DEPTH_VS = """
#version 330
in vec4 in_vert;
in mat4 i_model;
in vec4 i_extra;
uniform mat4 u_view_proj;
void main() {
    vec3 c2 = i_model[2].xyz;
    float l2 = dot(c2, c2);
    vec3 axis = l2 > 0.0 ? c2 * inversesqrt(l2) : vec3(0.0);
    vec3 w = (i_model * vec4(in_vert.xyz, 1.0)).xyz + in_vert.w * i_extra.x * axis;
    gl_Position = u_view_proj * vec4(w, 1.0);
}
"""

DEPTH_FS = """
#version 330
void main() {}
"""

FLOOR_VS = """
#version 330
in vec2 in_pos;              // [-1, 1]^2
uniform vec2 u_center;       // xz
uniform float u_half;        // half size, cm
uniform float u_floor_y;
uniform mat4 u_view_proj;
out vec3 v_world;
void main() {
    v_world = vec3(u_center.x + in_pos.x * u_half, u_floor_y, u_center.y + in_pos.y * u_half);
    gl_Position = u_view_proj * vec4(v_world, 1.0);
}
"""

FLOOR_FS = """
#version 330
in vec3 v_world;
uniform vec3 u_c0;
uniform vec3 u_c1;
uniform float u_tile;
uniform vec2 u_focus;
uniform vec2 u_fade;         // start, end radius of the fade into the background (cm)
uniform vec3 u_bg;
uniform vec3 u_eye;
uniform float u_fog_k;
out vec4 f_color;
void main() {
    // box-filtered checkerboard (analytic anti-aliasing, no moire at grazing angles); the floor is
    // unlit, so it is shaded directly in sRGB (no pow per pixel: the floor covers most pixels)
    vec2 p = v_world.xz / u_tile;
    vec2 w = fwidth(p) + 1e-5;
    vec2 i = 2.0 * (abs(fract((p - 0.5 * w) * 0.5) - 0.5) - abs(fract((p + 0.5 * w) * 0.5) - 0.5)) / w;
    float chk = 0.5 - 0.5 * i.x * i.y;
    vec3 col = mix(u_c0, u_c1, chk);
#if !defined(FLAT) && !defined(INNER)
    // INNER: the variant for the disc inside the fade radius (fade = 0 there; saves its cost)
    col = mix(col, u_bg, smoothstep(u_fade.x, u_fade.y, length(v_world.xz - u_focus)));
#endif
#ifndef FLAT
#ifdef FOG
    float d = length(v_world - u_eye) * u_fog_k;
    col = mix(col, u_bg, 1.0 - exp(-d * d));
#endif
#endif
    f_color = vec4(col, 1.0);
}
"""

FLOOR_SHADOW_VS = """
#version 330
in vec3 in_pos;              // footprint of the shadow frustum on the floor (world)
uniform mat4 u_view_proj;
out vec3 v_world;
void main() { v_world = in_pos; gl_Position = u_view_proj * vec4(in_pos, 1.0); }
"""

FLOOR_SHADOW_FS = """
#version 330
in vec3 v_world;
uniform vec2 u_focus;
uniform vec2 u_fade;
out vec4 f_color;
""" + COMMON + """
void main() {
    // multiplied onto the floor (blend DST_COLOR, ZERO): only pixels near the figures pay for PCF
    float sh = mix(1.0 - u_shadow_strength, 1.0, shadow_at(v_world, vec3(0.0, 1.0, 0.0)));
    float keep = smoothstep(u_fade.x, u_fade.y, length(v_world.xz - u_focus));
#ifdef FOG
    float d = length(v_world - u_eye) * u_fog_k;
    keep = max(keep, 1.0 - exp(-d * d));
#endif
    f_color = vec4(vec3(mix(sh, 1.0, keep)), 1.0);
}
"""

TRAIL_VS = """
#version 330
in vec3 in_pos;
in float in_t;               // frame index of this trail vertex
uniform mat4 u_view_proj;
out float v_t;
out vec3 v_world;
void main() {
    v_t = in_t;
    v_world = in_pos;
    gl_Position = u_view_proj * vec4(in_pos, 1.0);
}
"""

TRAIL_FS = """
#version 330
in float v_t;
in vec3 v_world;
uniform float u_now;         // current frame index
uniform float u_span;        // frames over which the trail fades out
uniform vec4 u_color;
out vec4 f_color;
""" + COMMON + """
void main() {
    if (v_t > u_now) discard;
    float age = (u_now - v_t) / max(u_span, 1.0);
    float a = u_color.a * clamp(1.0 - age, 0.15, 1.0);
    f_color = vec4(to_srgb(apply_fog(to_lin(u_color.rgb), v_world)), a);
}
"""

DOWNSAMPLE_VS = """
#version 330
in vec2 in_pos;
out vec2 v_uv;
void main() { v_uv = in_pos * 0.5 + 0.5; gl_Position = vec4(in_pos, 0.0, 1.0); }
"""

DOWNSAMPLE_FS = """
#version 330
in vec2 v_uv;
uniform sampler2D u_src;     // 2x size, linear filtering: one tap at a texel corner = 2x2 box mean
out vec4 f_color;
void main() { f_color = texture(u_src, v_uv); }
"""

SKINNED_VS = """
#version 330
in vec3 in_pos;
in vec3 in_normal;
in ivec4 in_joints;
in vec4 in_weights;
uniform sampler2D u_bones;   // RGBA32F, 4 texels (matrix columns) per joint row
uniform mat4 u_view_proj;
uniform vec4 u_color;
out vec3 v_world;
out vec3 v_normal;
out vec4 v_color;
out float v_emissive;
mat4 bone(int j) {
    return mat4(texelFetch(u_bones, ivec2(0, j), 0), texelFetch(u_bones, ivec2(1, j), 0),
                texelFetch(u_bones, ivec2(2, j), 0), texelFetch(u_bones, ivec2(3, j), 0));
}
void main() {
    mat4 m = in_weights.x * bone(in_joints.x) + in_weights.y * bone(in_joints.y)
           + in_weights.z * bone(in_joints.z) + in_weights.w * bone(in_joints.w);
    vec4 w = m * vec4(in_pos, 1.0);
    v_world = w.xyz;
    v_normal = mat3(m) * in_normal;
    v_color = u_color;
    v_emissive = 0.0;
    gl_Position = u_view_proj * w;
}
"""

SKINNED_DEPTH_VS = """
#version 330
in vec3 in_pos;
in ivec4 in_joints;
in vec4 in_weights;
uniform sampler2D u_bones;
uniform mat4 u_view_proj;
mat4 bone(int j) {
    return mat4(texelFetch(u_bones, ivec2(0, j), 0), texelFetch(u_bones, ivec2(1, j), 0),
                texelFetch(u_bones, ivec2(2, j), 0), texelFetch(u_bones, ivec2(3, j), 0));
}
void main() {
    mat4 m = in_weights.x * bone(in_joints.x) + in_weights.y * bone(in_joints.y)
           + in_weights.z * bone(in_joints.z) + in_weights.w * bone(in_joints.w);
    gl_Position = u_view_proj * (m * vec4(in_pos, 1.0));
}
"""

RESOLVE_FS = """
#version 330
uniform sampler2DMS u_src;   // figure layer: colour with alpha, transparent background
uniform ivec2 u_offset;      // where the layer's texel (0, 0) sits in the frame
out vec4 f_color;
void main() {
    // the layer holds premultiplied colour (opaque writes have alpha 1, blended writes use a
    // premultiplied "over"); average the samples and composite with blend (ONE, ONE_MINUS_SRC_ALPHA)
    ivec2 c = ivec2(gl_FragCoord.xy) - u_offset;
    vec4 acc = vec4(0.0);
    for (int i = 0; i < NSAMPLES; i++) acc += texelFetch(u_src, c, i);
    f_color = acc / float(NSAMPLES);
}
"""
