#version 330
uniform mat4 mvp;
uniform vec4 cam_z;             // third row of world_to_cam: depth along the optical axis
uniform mat4 light_mvp;         // world -> shadow map clip space (orthographic, so affine)
uniform float shadow_offset;    // normal offset in metres (about 1.5 shadow texels)
uniform vec3 sun_dir;
in vec3 in_pos; in vec3 in_normal; in vec2 in_uv; in vec3 in_tint; in vec2 in_mat; in float in_layer;
out vec3 v_world; out vec3 v_normal; out vec2 v_uv; out vec3 v_tint; out vec2 v_mat; out float v_z;
out vec3 v_light;
flat out float v_layer;
invariant gl_Position;          // bit-identical to the depth pre-pass
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_z = dot(cam_z, vec4(in_pos, 1.0));
    v_layer = in_layer;
    // shadow-map coordinates, offset along the normal on the sun's side (affine: exact per pixel)
    vec3 ns = dot(in_normal, sun_dir) >= 0.0 ? in_normal : -in_normal;
    v_light = (light_mvp * vec4(in_pos + ns * shadow_offset, 1.0)).xyz * 0.5 + 0.5;
    v_world = in_pos; v_normal = in_normal; v_uv = in_uv; v_tint = in_tint; v_mat = in_mat;
}
