#version 330
uniform sampler2DMS geo;
out vec2 f_out;
void main() { f_out = texelFetch(geo, ivec2(gl_FragCoord.xy), 0).xy; }  // sample 0, no blending
