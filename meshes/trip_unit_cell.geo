// Body-fitted simplified TRIP unit cell (Asgari & Moresi 2012, Fig. 8b; FEM variant of Fig. 9).
// Square [0, L]^2 of ferrite (physical surface 1) with a square austenite inclusion
// (physical surface 2, 14.75 %) centred at (0.3, 0.3) L and a square martensite
// inclusion (physical surface 3, 8.13 %) centred at (0.7, 0.7) L.  Periodic mesh (right
// edge = left edge, top = bottom).  Parameters (gmsh -setnumber NAME VALUE, or
// gmsh.parser.setNumber before gmsh.open):
//   L  side of the cell, h  target element size, quad  1 = quadrilaterals only.
DefineConstant[ L = 1.0, h = 0.1, quad = 0 ];

fa = 0.1475;   // austenite area fraction
fm = 0.0813;   // martensite area fraction
aa = Sqrt(fa) * L;
am = Sqrt(fm) * L;
ca = 0.3 * L;
cm = 0.7 * L;

Point(1) = {0, 0, 0, h};
Point(2) = {L, 0, 0, h};
Point(3) = {L, L, 0, h};
Point(4) = {0, L, 0, h};
Line(1) = {1, 2};   // bottom
Line(2) = {2, 3};   // right
Line(3) = {4, 3};   // top
Line(4) = {1, 4};   // left

Point(5) = {ca - aa / 2, ca - aa / 2, 0, h};
Point(6) = {ca + aa / 2, ca - aa / 2, 0, h};
Point(7) = {ca + aa / 2, ca + aa / 2, 0, h};
Point(8) = {ca - aa / 2, ca + aa / 2, 0, h};
Line(5) = {5, 6};
Line(6) = {6, 7};
Line(7) = {7, 8};
Line(8) = {8, 5};

Point(9) = {cm - am / 2, cm - am / 2, 0, h};
Point(10) = {cm + am / 2, cm - am / 2, 0, h};
Point(11) = {cm + am / 2, cm + am / 2, 0, h};
Point(12) = {cm - am / 2, cm + am / 2, 0, h};
Line(9) = {9, 10};
Line(10) = {10, 11};
Line(11) = {11, 12};
Line(12) = {12, 9};

Curve Loop(1) = {1, 2, -3, -4};
Curve Loop(2) = {5, 6, 7, 8};
Curve Loop(3) = {9, 10, 11, 12};
Plane Surface(1) = {1, 2, 3};   // ferrite matrix
Plane Surface(2) = {2};         // austenite
Plane Surface(3) = {3};         // martensite

Periodic Curve {2} = {4} Translate {L, 0, 0};
Periodic Curve {3} = {1} Translate {0, L, 0};

Physical Surface("ferrite", 1) = {1};
Physical Surface("austenite", 2) = {2};
Physical Surface("martensite", 3) = {3};

If (quad)
  // all quadrilaterals: recombine, then split every element (quads into 4, leftover
  // triangles into 3); the doubled size factor keeps the final size near h
  Mesh.Algorithm = 8;
  Mesh.MeshSizeFactor = 2;
  Recombine Surface {1, 2, 3};
  Mesh.SubdivisionAlgorithm = 1;
EndIf
