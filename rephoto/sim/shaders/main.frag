#version 330
uniform sampler2DArray tex;
uniform sampler2DShadow shadow_map;
uniform int use_shadow;
uniform int pcf4;
uniform float shadow_texel;    // one texel in shadow-map uv units
uniform vec3 sun_dir;          // toward the sun, NED
uniform vec3 sun_rad;
uniform vec3 amb_rad;
uniform vec3 cam_center;
uniform vec3 light_pos[16];
uniform vec3 light_rad[16];
uniform float light_r2[16];
in vec3 v_world; in vec3 v_normal; in vec2 v_uv; in vec3 v_tint; in vec2 v_mat; in float v_z;
in vec3 v_light;
flat in float v_layer;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec2 f_geo;  // (depth, unused): evaluated at the pixel centre
#CAMERA

float lit_fraction() {
    vec3 s = v_light;
    if (s.x < 0.0 || s.y < 0.0 || s.x > 1.0 || s.y > 1.0) return 1.0;
    s.z = min(s.z, 1.0);
    if (pcf4 == 0) return texture(shadow_map, s);
    float o = 0.75 * shadow_texel;
    return 0.25 * (texture(shadow_map, s + vec3(-o, -o, 0.0)) + texture(shadow_map, s + vec3(o, -o, 0.0))
                 + texture(shadow_map, s + vec3(-o, o, 0.0)) + texture(shadow_map, s + vec3(o, o, 0.0)));
}

void main() {
    vec4 texel = texture(tex, vec3(v_uv, v_layer));
#ifdef DECAL
    if (texel.a < 0.004) discard;             // only decals discard: opaque draws keep early-z
    float alpha = texel.a;
#else
    float alpha = 1.0;
#endif
    vec3 albedo = texel.rgb * texel.rgb * v_tint;  // sRGB-ish decode (gamma 2)
    vec3 n = normalize(v_normal);
    vec3 V = normalize(cam_center - v_world);
    if (dot(n, V) < 0.0) n = -n;                 // double-sided
    float ndl = max(dot(n, sun_dir), 0.0);
    float sh = (use_shadow == 1 && ndl > 0.0) ? lit_fraction() : 1.0;
    float hemi = 0.6 - 0.4 * n.z;                // more sky from above (NED: up is -z)
    float shin = 48.0;
    vec3 H = normalize(sun_dir + V);
    vec3 col = albedo * (sun_rad * (ndl * sh) + amb_rad * hemi);
    if (v_mat.y > 0.0) col += sun_rad * (v_mat.y * pow(max(dot(n, H), 0.0), shin) * ndl * sh);
    // N_LIGHTS is a compile-time constant (one program per count in use): llvmpipe runs a loop with
    // a uniform bound, or code behind a false branch, at full cost even when it does nothing.
#if N_LIGHTS > 0
    {
        for (int i = 0; i < N_LIGHTS; ++i) {
            vec3 L = light_pos[i] - v_world;
            float d2 = max(dot(L, L), 1e-4);
            vec3 Ln = L * inversesqrt(d2);
            float nl = max(dot(n, Ln), 0.0);
            col += light_rad[i] * (albedo * (nl * min(1.0, light_r2[i] / d2)));  // diffuse only
        }
    }
#endif
    col += albedo * v_mat.x;                     // emissive
    f_color = vec4(camera_response(col), alpha);
    f_geo = vec2(v_z, alpha);
}
