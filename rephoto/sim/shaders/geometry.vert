#version 330
uniform mat4 mvp;
uniform mat4 world_to_cam;
in vec3 in_pos; in vec2 in_uv; in float in_id;
out float v_z; out vec2 v_uv; flat out float v_id;
invariant gl_Position;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_z = (world_to_cam * vec4(in_pos, 1.0)).z;
    v_uv = in_uv; v_id = in_id;
}
