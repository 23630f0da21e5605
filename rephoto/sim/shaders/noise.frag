#version 330
// Sensor noise, as its own pass over the finished image (llvmpipe pays for code behind a false branch,
// so noise-free frames must not carry it): decode, add read + shot noise, re-encode.
uniform sampler2D img;
uniform float gamma;
uniform uint seed; uniform float noise_read; uniform float noise_shot;
out vec4 f_color;
uvec3 pcg3d(uvec3 v) {
    v = v * 1664525u + 1013904223u;
    v.x += v.y * v.z; v.y += v.z * v.x; v.z += v.x * v.y;
    v ^= v >> 16u;
    v.x += v.y * v.z; v.y += v.z * v.x; v.z += v.x * v.y;
    return v;
}
vec3 gauss3(uvec2 px) {
    uvec3 a = pcg3d(uvec3(px, seed));
    uvec3 b = pcg3d(a ^ uvec3(0x9E3779B9u, 0x85EBCA6Bu, 0xC2B2AE35u));
    vec3 u1 = (vec3(a >> 8u) + 0.5) / 16777216.0;
    vec3 u2 = vec3(b >> 8u) / 16777216.0;
    return sqrt(-2.0 * log(u1)) * cos(6.28318530718 * u2);
}
void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    vec3 lin = pow(texelFetch(img, px, 0).rgb, vec3(gamma));
    vec3 sigma = sqrt(noise_read * noise_read + noise_shot * noise_shot * lin);
    lin += sigma * gauss3(uvec2(px));
    f_color = vec4(pow(clamp(lin, 0.0, 1.0), vec3(1.0 / gamma)), 1.0);
}
