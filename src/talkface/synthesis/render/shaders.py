"""GLSL sources of the EGL renderer: Blinn-Phong with a key and a fill light, dark red
back faces, iris and pupil drawn per pixel around each eyeball's forward axis, and the fade of
the mesh's cut edges into the background."""

from __future__ import annotations

_VERTEX_SHADER = """
#version 330
uniform mat4 mvp;
uniform mat4 model_view;
uniform float point_size;
in vec3 in_pos;
in vec3 in_normal;
in vec4 in_colour;
in vec4 in_eye;
out vec3 v_normal;
out vec3 v_pos;
out vec4 v_colour;
out vec4 v_eye;
void main() {
    vec4 p = model_view * vec4(in_pos, 1.0);
    v_pos = p.xyz;
    v_colour = in_colour;
    v_eye = in_eye;
    v_normal = mat3(model_view) * in_normal;
    gl_Position = mvp * vec4(in_pos, 1.0);
    gl_PointSize = point_size;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform vec3 inside;
uniform vec3 flat_colour;
uniform bool use_flat;
uniform vec3 iris;
uniform vec2 eye_angles;
uniform vec3 background;
in vec3 v_normal;
in vec3 v_pos;
in vec4 v_colour;
in vec4 v_eye;
out vec4 f_colour;
void main() {
    if (use_flat) { f_colour = vec4(flat_colour, 1.0); return; }
    vec3 n = normalize(v_normal);
    vec3 base = v_colour.rgb;
    if (v_eye.w > 0.5) {  // an eyeball: iris and pupil around its forward axis
        float a = acos(clamp(normalize(v_eye.xyz).z, -1.0, 1.0));
        if (a < eye_angles.y) base = vec3(0.03);
        else if (a < eye_angles.x) base = iris;
    }
    if (!gl_FrontFacing) { n = -n; base = inside; }
    vec3 view = normalize(-v_pos);
    vec3 key = normalize(vec3(-0.45, 0.55, 0.70));
    vec3 fill = normalize(vec3(0.60, -0.10, 0.80));
    float diff = 0.75 * max(dot(n, key), 0.0) + 0.30 * max(dot(n, fill), 0.0);
    float spec = pow(max(dot(n, normalize(key + view)), 0.0), 24.0);
    vec3 c = base * (0.18 + diff) + vec3(0.10) * spec;
    // v_colour.a: how far the mesh's cut edge fades into the background
    f_colour = vec4(mix(pow(clamp(c, 0.0, 1.0), vec3(1.0 / 1.2)), background, v_colour.a), 1.0);
}
"""
