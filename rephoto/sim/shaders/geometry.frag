#version 330
uniform sampler2DArray tex;
in float v_z; in vec2 v_uv; flat in float v_id;
out vec2 f_out;
void main() {
#ifdef DECAL
    if (texture(tex, vec3(v_uv, 0.0)).a < 0.25) discard;
#endif
    f_out = vec2(v_z, v_id + 1.0);
}
